import sys

from services.dashboard.main import main

sys.exit(main())
