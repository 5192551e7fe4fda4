import os
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
EXPERIMENTS = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(os.path.dirname(EXPERIMENTS), "training"))
sys.path.insert(0, EXPERIMENTS)
torch.set_num_threads(1)
