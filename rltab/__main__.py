import sys

from rltab.cli import main

sys.exit(main())
