from services.sensor_sim.node import main
from shared.service import exit_process

exit_process(main())
