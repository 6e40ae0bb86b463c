import sys

from hift.cli.main import main

sys.exit(main())
