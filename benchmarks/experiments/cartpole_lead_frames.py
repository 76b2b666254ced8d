"""The pixel cart-pole with frames that show the positions one Euler step ahead: a test of the
diagnosis that Gymnasium's explicit Euler integrator hides a push from the next frame.

CartPole-v1 moves ``x`` and ``θ`` with the *old* velocities, so the frame after a push is the
same whichever way it pushed (``cartpole_action_effect.py --k 1``). Here every frame draws the
state at ``x + τ ẋ`` and ``θ + τ θ̇`` instead (the positions the next step will reach; dynamics,
rewards, terminations and starts unchanged), so the frame pair holds the current velocities and
the next frame shows the push. Not an env to ship (its frames are not Gymnasium's picture of the
state): a control experiment. Arguments are ``cartpole_sampler.py``'s, at the default ``dt``.

python benchmarks/experiments/cartpole_lead_frames.py --theta-max 0.2095 model.epochs=8 \
    'model.kwargs={"glimpse": 2}'
"""

import runpy
from pathlib import Path

from ccmbrl.envs import CartPoleRenderer, get_env_record

TAU = get_env_record("CartPole-v1").default_dt
_parts = CartPoleRenderer._parts


def _lead_parts(self, cols, xp):  # noqa: ANN001, ANN202 - the renderer's own signature
    x, x_dot, theta, theta_dot = cols
    return _parts(self, [x + TAU * x_dot, x_dot, theta + TAU * theta_dot, theta_dot], xp)


CartPoleRenderer._parts = _lead_parts  # every pixel cart-pole of this process: data and control
runpy.run_path(str(Path(__file__).with_name("cartpole_sampler.py")), run_name="__main__")
