import sys

from services.bof_estimator.node import main

sys.exit(main())
