"""File formats: g2o and Sim(3) pose graphs, TUM/KITTI/EuRoC trajectories, datasets."""
