import sys

from viresad.cli import main

sys.exit(main())
