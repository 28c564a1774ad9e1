import sys

from ehope.cli import main

sys.exit(main())
