import sys

from services.record.recorder import main

sys.exit(main())
