import sys

from teto_ros.cli import main

sys.exit(main())
