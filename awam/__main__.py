import sys

from awam.cli import main

sys.exit(main())
