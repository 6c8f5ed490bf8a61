import sys

from tmd_bayes.cli import main

if __name__ == "__main__":  # guarded: worker processes started by "spawn" import this module again
    sys.exit(main())
