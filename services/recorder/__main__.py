from services.recorder.node import main
from shared.service import exit_process

exit_process(main())
