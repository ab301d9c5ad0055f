# Paper 1's cost sweep: image cost C_b x move cost C_l x seed over the VPR MOMDP of
# configs/vpr_small.yaml (9 viewpoints, 4 routes). All axes are vmapped: one group, one compile;
# 5 x 5 x 2 = 50 runs in 2 chunks of 25.
# The observation model: synthetic PDVs (see avr/sweep/vpr_exp.py) unless obs_model names the
# pdv_ws<k>.npz of an `python -m experiments.vpr` run (--set base.obs_model=DIR/pdv_ws1.npz).
name: vpr_costs
experiment: vpr
base:
  vpr_config: configs/vpr_small.yaml
  solver: {steps: 32, trials: 8}
  eval: {episodes: 64, horizon: 20}
axes:
  image_cost: [0.0, 1.0, 5.0, 10.0, 20.0]
  move_cost: [0.0, 2.0, 15.0, 25.0, 40.0]
seeds: 2
chunk_size: 25
