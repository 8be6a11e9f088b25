import sys

from services.flightlink.main import main

sys.exit(main())
