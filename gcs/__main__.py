import sys

from gcs.cli import main

# Guarded: Dask's local workers are spawned processes, which import the parent's __main__.
if __name__ == "__main__":
    sys.exit(main())
