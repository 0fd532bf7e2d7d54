import sys

from services.policy.service import main

sys.exit(main())
