"""Cart-pole equations of motion (gymnasium's Euler step) and the paper's shaped reward.

Written once here; the env steps with `cartpole_step`, the physics-informed decoder calls it
through `CartPolePhysics` with gravity and force supplied by a network of the latent context,
and the factor speculator inverts it.
"""

from __future__ import annotations

import torch

from metadreamer_rl.families.cartpole.task import CARTPOLE

__all__ = ["CartPolePhysics", "accelerations", "cartpole_step", "push_direction", "shaped_reward"]

_C = CARTPOLE.constants
MASSCART, MASSPOLE, LENGTH, TAU = _C["masscart"], _C["masspole"], _C["length"], _C["tau"]
TOTAL_MASS = MASSCART + MASSPOLE
POLEMASS_LENGTH = MASSPOLE * LENGTH
THETA_THRESHOLD, X_THRESHOLD = _C["theta_threshold"], _C["x_threshold"]


def push_direction(action: torch.Tensor) -> torch.Tensor:
    """+1 for a push to the right, -1 to the left, from one-hot actions ``[..., 2]``."""
    action = action.to(torch.get_default_dtype())
    return action[..., 1:2] - action[..., 0:1]


def accelerations(
    state: torch.Tensor, force: torch.Tensor, gravity: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cart and pole accelerations ``(x_acc, theta_acc)``, each ``[..., 1]`` (Florian 2005).

    ``force`` is the signed push ``[..., 1]``, ``gravity`` ``[..., 1]``.
    """
    theta, theta_dot = state[..., 2:3], state[..., 3:4]
    cos, sin = torch.cos(theta), torch.sin(theta)
    temp = (force + POLEMASS_LENGTH * theta_dot.square() * sin) / TOTAL_MASS
    theta_acc = (gravity * sin - cos * temp) / (
        LENGTH * (4.0 / 3.0 - MASSPOLE * cos.square() / TOTAL_MASS)
    )
    x_acc = temp - POLEMASS_LENGTH * theta_acc * cos / TOTAL_MASS
    return x_acc, theta_acc


def cartpole_step(
    state: torch.Tensor, direction: torch.Tensor, gravity: torch.Tensor, force_mag: torch.Tensor
) -> torch.Tensor:
    """One explicit-Euler step of gymnasium's CartPole, batched over ``[..., 4]`` states.

    Args:
        state: ``(x, x_dot, theta, theta_dot)``, ``[..., 4]``.
        direction: push direction (+1 right, -1 left), ``[..., 1]``.
        gravity: ``[..., 1]`` in m/s^2.
        force_mag: ``[..., 1]`` in N.
    """
    x_acc, theta_acc = accelerations(state, direction * force_mag, gravity)
    x, x_dot, theta, theta_dot = state.unbind(-1)
    return torch.stack(
        [
            x + TAU * x_dot,
            x_dot + TAU * x_acc[..., 0],
            theta + TAU * theta_dot,
            theta_dot + TAU * theta_acc[..., 0],
        ],
        dim=-1,
    )


def shaped_reward(state: torch.Tensor) -> torch.Tensor:
    """``2 - 0.3 tanh|x| - 0.2 tanh|x_dot| - 0.3 tanh|theta| - 0.2 tanh|theta_dot|``, ``[..., 1]``.

    The appendix writes the angle term as ``tanh|theta - theta_thrd|``. Read literally it would
    reward leaning to the termination angle, the opposite of its stated purpose (keep the pole
    upright); we read ``theta_thrd`` in that term as the balanced reference angle, 0. In the
    termination rule ``theta_thrd`` keeps gymnasium's meaning, 12 degrees.
    """
    weights = state.new_tensor([0.3, 0.2, 0.3, 0.2])
    return 2.0 - (weights * torch.tanh(state.abs())).sum(-1, keepdim=True)


class CartPolePhysics:
    """The cart-pole law with the two task-dependent parameters left to the caller.

    ``params[..., 0]`` is gravity (m/s^2) and ``params[..., 1]`` the force magnitude (N); actions
    are one-hot ``[..., 2]``.
    """

    num_params = 2
    # Typical magnitudes (Earth gravity, gymnasium's push): decoders output params in these units.
    param_scale = (9.8, 10.0)

    def __call__(
        self, state: torch.Tensor, action: torch.Tensor, params: torch.Tensor
    ) -> torch.Tensor:
        """Next state ``[..., 4]``."""
        return cartpole_step(state, push_direction(action), params[..., 0:1], params[..., 1:2])
