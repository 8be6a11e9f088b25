import sys

from services.arbiter.main import main

sys.exit(main())
