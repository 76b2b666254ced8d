"""Per-latent spread of ln det W in a refit β sweep folder: exact (eps 1e-30) vs the training
objective's floor (eps 1e-6), on each seed's held-out transitions.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/experiments/regulariser_gramian_spread.py \\
        sweeps/frameae_n3000 --seeds 0,4 --betas 0,0.001,0.01
"""

import argparse

import numpy as np
import torch

from ccmbrl.control import log_det_gramian
from ccmbrl.data import TransitionDataset
from ccmbrl.evaluation import encode_means
from ccmbrl.models import WorldModel
from ccmbrl.models.actions import to_model_action

parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("out", help="the sweep folder (its data/ and models/)")
parser.add_argument("--seeds", required=True, type=lambda s: [int(x) for x in s.split(",")],
                    help="comma-separated seeds of the sweep, e.g. 0,4")  # fmt: skip
parser.add_argument("--betas", required=True, type=lambda s: [float(x) for x in s.split(",")],
                    help="comma-separated β values of its refits, e.g. 0,0.001,0.01")  # fmt: skip
args = parser.parse_args()
out, seeds, betas = args.out, args.seeds, args.betas
torch.set_num_threads(1)
for s in seeds:
    ds = TransitionDataset.load(f"{out}/data/eval_seed{s}")
    for b in betas:
        m = WorldModel.load(f"{out}/models/seed{s}/beta{b:g}.pt").eval()
        z = encode_means(m, ds.obs[:2000])
        a = to_model_action(ds.action_space, ds.action[:2000])
        A, B = m.linearize(z, a)
        A, B = A.detach().double(), B.detach().double()
        x = log_det_gramian(A, B, eps=1e-30).numpy()
        y = log_det_gramian(A, B, eps=1e-6).numpy()
        print(
            f"seed {s} β {b:g}: exact mean {x.mean():.2f}, median {np.median(x):.2f}, "
            f"5th percentile {np.percentile(x, 5):.2f}, share below −30 {(x < -30).mean():.3f}; "
            f"floored (eps 1e-6) mean {y.mean():.2f}"
        )
