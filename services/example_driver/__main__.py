from services.example_driver.node import main
from shared.service import exit_process

exit_process(main())
