"""A point mass pushed along a line with viscous friction: a system that lives outside paampc.

It is registered only through the ``paampc.systems`` entry point of the distribution
``paampc-pointmass`` beside this package (``tests/plugins/*.dist-info``), exactly as a package
installed from elsewhere would register one; the tests put ``tests/plugins`` on the path. It is
small enough to go through synthesis, training, a study and the simulated robot in CI.

States (p [m], v [m/s]), input F [N]; m v̇ = F − c v with θ = (m, c).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from workers.systems import (
    BenchmarkSizes,
    CampaignRecipe,
    CampaignTargets,
    Episode,
    EpisodeOutcome,
    EpisodeTask,
    NetworkDefaults,
    NetworkSettings,
    OcpSettings,
    Parameter,
    SamplingRegion,
    StudyDefaults,
    System,
)

CRASH_POSITION = 3.0
"""|p| beyond this [m] ends an episode as a crash."""


class PointMass(System):
    """Bring a point mass to rest at the origin."""

    name = "pointmass"
    state_names = ("p", "v")
    state_units = ("m", "m/s")
    input_names = ("F",)
    input_units = ("N",)
    parameters = (
        Parameter("m", "kg", 1.0, 0.5, "moved mass", physical_min=0.1),
        Parameter("c", "N s/m", 0.2, 0.2, "viscous friction coefficient", physical_min=0.0),
    )
    u_min = (-5.0,)
    u_max = (5.0,)
    default_region = SamplingRegion(lower=(-1.5, -1.5), upper=(1.5, 1.5))
    ocp_settings = OcpSettings(dt=0.1, horizon=15, substeps=1, starts=2, max_iter=100)
    networks = NetworkDefaults(action=NetworkSettings((32, 32)), sensitivity=NetworkSettings((32, 32)))
    study = StudyDefaults(length_init=0.8, failure_tolerance=None, failure_reward=-1.0)
    benchmark = BenchmarkSizes(
        samples=40,
        fd_samples=10,
        shard_size=10,
        split_samples=5,
        target_rate=50_000,
        reference="the cartpole's target, 10,000/core-hour",
        reference_rate=10_000,
    )

    # the point mass settles the same told any θ in its bounds (a gain of 0.0004 [−0.0009, 0.0018]
    # on 30 instances, measured): its campaign's targets are staying up and settling, not adapting
    campaign_targets = CampaignTargets(crash_free=0.95, success_true=0.9, gain_above=None)
    campaign_recipe = CampaignRecipe(
        first_samples={"task": 300, "uniform": 100},
        round_samples={"task": 100, "policy": 100},
        probe_instances=10,
        shard_size=100,
        epochs=150,
        batch_size=64,
        test_instances=30,
    )

    def task(self) -> SettleAtOrigin:
        return SettleAtOrigin()

    def dynamics(self, x: ca.SX, u: ca.SX, theta: ca.SX) -> ca.SX:
        return ca.vertcat(x[1], (u[0] - theta[1] * x[1]) / theta[0])

    def stage_cost(self, x: ca.SX, u: ca.SX) -> ca.SX:
        return self.ocp_settings.dt * (10.0 * x[0] ** 2 + 0.5 * x[1] ** 2 + 0.1 * u[0] ** 2)

    def terminal_cost(self, x: ca.SX) -> ca.SX:
        return 20.0 * x[0] ** 2 + 5.0 * x[1] ** 2


class SettleAtOrigin(EpisodeTask):
    """4 s from p = 1 m at rest; reward −mean p² (0 is perfect), −1 on leaving |p| ≤ 3 m."""

    duration_s = 4.0
    start_label = "offset"

    def initial_state(self) -> np.ndarray:
        return np.array([1.0, 0.0])

    def stop(self):
        return lambda x: bool(abs(x[0]) > CRASH_POSITION)

    def outcome(self, episode: Episode) -> EpisodeOutcome:
        states = episode.states
        if episode.diverged or np.any(np.abs(states[:, 0]) > CRASH_POSITION):
            return EpisodeOutcome(-1.0, True, f"left |p| <= {CRASH_POSITION} m")
        return EpisodeOutcome(-float(np.mean(states[1:, 0] ** 2)), False)

    def succeeded(self, episode: Episode) -> bool:
        """Within 5 cm of the origin over the last second."""
        last = episode.states[-max(1, round(1.0 / episode.dt)) :, 0]
        return not self.outcome(episode).crashed and bool(np.all(np.abs(last) < 0.05))
