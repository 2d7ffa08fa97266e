from mbb_suite.mpc.config import MPCConfig, PolicyConfig
from mbb_suite.mpc.solver import MPCResult, MPCSolver, box_distance, obstacle_boxes
