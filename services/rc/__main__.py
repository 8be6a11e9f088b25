import sys

from services.rc.main import main

sys.exit(main())
