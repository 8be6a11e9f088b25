import sys

from services.pilot.main import main

sys.exit(main())
