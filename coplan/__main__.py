import sys

from coplan.cli import main

sys.exit(main())
