import sys

from vehicle_agent.cli import main

sys.exit(main())
