import sys

from koi.services.policy.service import main

sys.exit(main())
