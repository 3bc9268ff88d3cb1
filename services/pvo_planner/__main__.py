import sys

from services.pvo_planner.node import main

sys.exit(main())
