from mbb_suite.mpc.config import MPCConfig, PolicyConfig
from mbb_suite.mpc.solver import MPCResult, MPCSolver, box_distance, obstacle_boxes
from mbb_suite.mpc.policy import MPCPolicy, PolicyStep, get_solver
