import sys

from flightapp.cli.main import main

sys.exit(main())
