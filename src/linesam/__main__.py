import sys

from linesam.cli import main

sys.exit(main())
