import sys

from tmd_bayes.cli import main

sys.exit(main())
