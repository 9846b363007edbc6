"""The KUKA LBR iiwa 7 in PyBullet (A.1, A.2, A.9), stepped one decision step at a time.

A decision step is 1 s = ``control_steps_per_decision`` control steps of ``control_step_s``;
one ``stepSimulation`` is one control step (``fixedTimeStep`` = control step, split into
``physics_substeps`` substeps, 12 x 1/240 s). Joints run under VELOCITY_CONTROL with the
commanded velocity blended from the measured one to the action (Eq. 4.1). PyBullet enforces
the URDF's joint limits (Table A.7).

The arm is alone in the world and PyBullet tests a multibody's links against each other only
when asked (``URDF_USE_SELF_COLLISION``), so collision detection can never find a contact:
it is switched off, which leaves every trajectory bit-identical (tests/test_engine.py) and
takes about a third off the physics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet
import pybullet_data
from pybullet_utils.bullet_client import BulletClient

from workers.blending import blend_velocity, control_taus
from workers.config import N_JOINTS, ExperimentConfig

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
        self._client = BulletClient(connection_mode=pybullet.DIRECT)
        self._client.setAdditionalSearchPath(pybullet_data.getDataPath())
        self._robot = -1
        self._taus = control_taus(config.control_steps_per_decision)
        self.lower, self.upper = self._load()

    def _load(self) -> tuple[np.ndarray, np.ndarray]:
        c = self._client
        c.resetSimulation()
        c.setGravity(0.0, 0.0, -9.81)
        c.setPhysicsEngineParameter(
            fixedTimeStep=self.config.control_step_s,
            numSubSteps=self.config.physics_substeps,
            deterministicOverlappingPairs=1,
        )
        self._robot = c.loadURDF(URDF_PATH, useFixedBase=True)
        for link in range(-1, c.getNumJoints(self._robot)):  # -1: the base; nothing to collide with
            c.setCollisionFilterGroupMask(self._robot, link, collisionFilterGroup=0, collisionFilterMask=0)
        info = [c.getJointInfo(self._robot, j) for j in range(N_JOINTS)]
        return np.array([i[8] for i in info]), np.array([i[9] for i in info])

    def reset(self) -> np.ndarray:
        """Back to the initial configuration at zero velocity; returns the state S_0."""
        self._load()
        for j, q in enumerate(self.config.initial_joint_positions):
            self._client.resetJointState(self._robot, j, targetValue=q, targetVelocity=0.0)
        return self.state()

    def state(self) -> np.ndarray:
        """S = (theta, omega): 7 joint positions (rad) and 7 joint velocities (rad/s)."""
        joints = self._client.getJointStates(self._robot, range(N_JOINTS))
        return np.array([j[0] for j in joints] + [j[1] for j in joints])

    def end_effector_position(self) -> np.ndarray:
        link = self._client.getLinkState(self._robot, END_EFFECTOR_LINK, computeForwardKinematics=True)
        return np.array(link[4])

    def step(self, action: np.ndarray) -> DecisionStep:
        """Run one decision step towards ``action`` (7 target joint velocities, rad/s)."""
        c = self._client
        v_current = self.state()[N_JOINTS:]
        commanded = blend_velocity(self._taus, v_current, action)
        positions = np.empty_like(commanded)
        velocities = np.empty_like(commanded)
        forces = [self.config.max_joint_force] * N_JOINTS
        for k, v in enumerate(commanded):
            c.setJointMotorControlArray(
                self._robot, range(N_JOINTS), pybullet.VELOCITY_CONTROL, targetVelocities=v, forces=forces
            )
            c.stepSimulation()
            s = self.state()
            positions[k], velocities[k] = s[:N_JOINTS], s[N_JOINTS:]
        return DecisionStep(commanded, positions, velocities, np.concatenate([positions[-1], velocities[-1]]))

    def close(self) -> None:
        self._client.disconnect()
