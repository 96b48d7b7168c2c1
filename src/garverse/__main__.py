import sys

from garverse.cli.main import main

sys.exit(main())
