import sys

from koi.services.up.main import main

sys.exit(main())
