import sys

from spherevlad_ros.cli import main

sys.exit(main())
