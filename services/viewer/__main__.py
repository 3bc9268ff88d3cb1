import sys

from services.viewer.node import main

sys.exit(main())
