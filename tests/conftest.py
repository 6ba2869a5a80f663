import os
import warnings

os.environ.setdefault("LP_NUM_THREADS", "1")
warnings.filterwarnings("ignore", message=".*Requested to use render device.*")
