import sys

from navd.cli import main

sys.exit(main())
