import sys

from services.supervisor.node import main

sys.exit(main())
