import sys

from services.gesture.main import main

sys.exit(main())
