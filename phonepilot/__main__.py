import sys

from phonepilot.cli import main

sys.exit(main())
