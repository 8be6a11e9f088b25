import sys

from services.capture.main import main

sys.exit(main())
