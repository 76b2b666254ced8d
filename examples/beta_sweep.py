"""A β sweep from Python: the paper's fine-tune protocol on the pendulum, then its report.

    .venv/bin/python examples/beta_sweep.py            # ~5 minutes on 2 cores (quick budget)
    .venv/bin/python examples/beta_sweep.py --full     # the preset budget (much longer)

Rerunning resumes: finished (β, seed) cells in the output folder are kept.
"""

import argparse

from ccmbrl.report import summary_table
from ccmbrl.sweep import make_config, run_sweep


def main() -> None:
    """Run the sweep and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="the full preset budget")
    parser.add_argument("--out", default="sweeps/example_pendulum", help="output folder")
    args = parser.parse_args()

    env_id = "ccmbrl/PixelPendulum-v1"
    # the preset runs the pendulum at the paper's dt = 0.1 with horizon 10 and R = 0.01
    config = make_config(env_id, quick=not args.full)
    result = run_sweep(
        env_id,
        betas=[0.0, 0.05, 0.5],
        seeds=1 if not args.full else 3,
        protocol="finetune",  # one β = 0 base model per seed, every β fine-tuned from it
        out=args.out,
        config=config,
    )
    print(summary_table(result["summary"]))
    for name, path in result["paths"].items():
        print(f"{name}: {path}")


if __name__ == "__main__":
    main()
