import sys

from services.handpose.main import main

sys.exit(main())
