import sys

from koi.services.router.service import main

sys.exit(main())
