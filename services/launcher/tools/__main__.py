import sys

from services.launcher.tools import main

sys.exit(main())
