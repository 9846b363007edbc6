"""The KUKA LBR iiwa 7 in PyBullet (A.1, A.2, A.9), stepped one decision step at a time.

A decision step is 1 s = ``control_steps_per_decision`` control steps of ``control_step_s``;
one ``stepSimulation`` is one control step (``fixedTimeStep`` = control step, split into
``physics_substeps`` substeps, 12 x 1/240 s). Joints run under VELOCITY_CONTROL with the
commanded velocity blended from the measured one to the action (Eq. 4.1). PyBullet enforces
the URDF's joint limits (Table A.7).

The arm is alone in the world and PyBullet tests a multibody's links against each other only
when asked (``URDF_USE_SELF_COLLISION``), so collision detection can never find a contact:
it is switched off, which leaves every trajectory bit-identical (tests/test_engine.py) and
saves the collision pass of every substep. The three calls of a control step are bound to the
client once, without ``BulletClient``'s per-call lookup and a numpy row per control step
(docs/performance.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np
import pybullet
import pybullet_data

from engine.blending import blend_velocity, control_taus
from engine.config import N_JOINTS, ExperimentConfig

URDF_PATH = "kuka_iiwa/model.urdf"
END_EFFECTOR_LINK = N_JOINTS - 1  # lbr_iiwa_link_7


def urdf_file() -> str:
    """Absolute path of the URDF the simulation loads (also what recordings show)."""
    return f"{pybullet_data.getDataPath()}/{URDF_PATH}"


@dataclass(frozen=True)
class DecisionStep:
    """What one decision step produced: the control-step trajectory and the next state."""

    commanded_velocity: np.ndarray  # (control steps, 7) rad/s, Eq. 4.1
    joint_positions: np.ndarray  # (control steps, 7) rad, measured after each control step
    joint_velocities: np.ndarray  # (control steps, 7) rad/s, measured after each control step
    next_state: np.ndarray  # (14,) = last joint positions, velocities


class KukaEnv:
    """Fixed-base iiwa in DIRECT mode. ``reset`` rebuilds the world, so an episode's physics
    depends only on the episode's actions, never on what ran in this process before."""

    def __init__(self, config: ExperimentConfig) -> None:
        self.config = config
        self.client_id = pybullet.connect(pybullet.DIRECT)
        self._set_velocities = partial(pybullet.setJointMotorControlArray, physicsClientId=self.client_id)
        self._step_simulation = partial(pybullet.stepSimulation, physicsClientId=self.client_id)
        self._joint_states = partial(pybullet.getJointStates, physicsClientId=self.client_id)
        self._joints = list(range(N_JOINTS))
        self._forces = [config.max_joint_force] * N_JOINTS
        self._call(pybullet.setAdditionalSearchPath, pybullet_data.getDataPath())
        self._robot = -1
        self._taus = control_taus(config.control_steps_per_decision)
        self.lower, self.upper = self._load()

    def _call(self, function, *args, **kwargs):
        """A pybullet function on this environment's physics client."""
        return function(*args, **kwargs, physicsClientId=self.client_id)

    def _load(self) -> tuple[np.ndarray, np.ndarray]:
        c = self._call
        c(pybullet.resetSimulation)
        c(pybullet.setGravity, 0.0, 0.0, -9.81)
        c(
            pybullet.setPhysicsEngineParameter,
            fixedTimeStep=self.config.control_step_s,
            numSubSteps=self.config.physics_substeps,
            deterministicOverlappingPairs=1,
        )
        self._robot = c(pybullet.loadURDF, URDF_PATH, useFixedBase=True)
        for link in range(-1, c(pybullet.getNumJoints, self._robot)):  # -1: the base; nothing to collide with
            c(pybullet.setCollisionFilterGroupMask, self._robot, link, collisionFilterGroup=0, collisionFilterMask=0)
        info = [c(pybullet.getJointInfo, self._robot, j) for j in range(N_JOINTS)]
        return np.array([i[8] for i in info]), np.array([i[9] for i in info])

    def reset(self) -> np.ndarray:
        """Back to the initial configuration at zero velocity; returns the state S_0."""
        self._load()
        for j, q in enumerate(self.config.initial_joint_positions):
            self._call(pybullet.resetJointState, self._robot, j, targetValue=q, targetVelocity=0.0)
        return self.state()

    def state(self) -> np.ndarray:
        """S = (theta, omega): 7 joint positions (rad) and 7 joint velocities (rad/s)."""
        return np.array(self._measure())

    def _measure(self) -> tuple[float, ...]:
        """The 7 joint positions, then the 7 joint velocities, as PyBullet reports them."""
        positions, velocities, _, _ = zip(*self._joint_states(self._robot, self._joints), strict=False)
        return positions + velocities

    def end_effector_position(self) -> np.ndarray:
        link = self._call(pybullet.getLinkState, self._robot, END_EFFECTOR_LINK, computeForwardKinematics=True)
        return np.array(link[4])

    def step(self, action: np.ndarray) -> DecisionStep:
        """Run one decision step towards ``action`` (7 target joint velocities, rad/s)."""
        v_current = self.state()[N_JOINTS:]
        commanded = blend_velocity(self._taus, v_current, action)
        measured = []
        for v in commanded.tolist():
            self._set_velocities(
                self._robot, self._joints, pybullet.VELOCITY_CONTROL, targetVelocities=v, forces=self._forces
            )
            self._step_simulation()
            measured.append(self._measure())
        trajectory = np.array(measured)  # (control steps, 14)
        return DecisionStep(commanded, trajectory[:, :N_JOINTS], trajectory[:, N_JOINTS:], trajectory[-1].copy())

    def close(self) -> None:
        if self.client_id >= 0:
            pybullet.disconnect(physicsClientId=self.client_id)
            self.client_id = -1

    def __del__(self) -> None:  # as BulletClient did: an environment never closed still lets go of its client
        try:
            self.close()
        except pybullet.error:
            pass
