"""Baseline methods behind artpose's interfaces: classical root registrars (Open3D ICP, KISS-ICP,
FPFH + RANSAC), the greedy chamfer-descent agent, and the method rows registered by name
(``baselines.methods``). Submodules are imported on demand so ``import baselines`` stays light."""
