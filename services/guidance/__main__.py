import sys

from services.guidance.service import main

sys.exit(main())
