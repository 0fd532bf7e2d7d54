import sys

from koi.services.guidance.service import main

sys.exit(main())
