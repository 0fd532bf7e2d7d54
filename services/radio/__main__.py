import sys

from koi.services.radio.service import main

sys.exit(main())
