import sys

from services.router.node import main

sys.exit(main())
