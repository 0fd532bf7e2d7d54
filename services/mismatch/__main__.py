import sys

from koi.services.mismatch.main import main

sys.exit(main())
