import sys

from services.sensor_sim.node import main

sys.exit(main())
