import sys

from .replica import main

sys.exit(main())
