import sys

from services.foxglove.main import main

sys.exit(main())
