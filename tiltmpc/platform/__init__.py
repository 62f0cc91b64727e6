"""The execution stage: Pinocchio kinematics, Ruckig jerk limiting, setpoints and the executed motion."""
