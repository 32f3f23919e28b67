import os

import torch

# Tests run on 2 cores: one torch thread avoids oversubscription with env worker processes.
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")
