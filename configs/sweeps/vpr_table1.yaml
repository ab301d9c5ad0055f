# Paper 1's Table I as a sweep: every run is one whole `python -m experiments.vpr` evaluation
# (avr/sweep/vpr_table1_exp.py: perception, one solve_batch over every workspace and CNN
# training, the five methods on the test protocol; the runner's stages and keys), its columns
# <WS1|WS2|WS3|pooled>.<method>.<success_rate|mean_observations|mean_travel>.
# Any key of configs/vpr_small.yaml is an axis; here the image cost C_b around the paper's 5.
# The row costs.image_cost = 5.0, seed 0 IS the runner's table:
#   python -m experiments.vpr --config configs/vpr_small.yaml --out DIR   (summary.json's
#   workspaces.WSk.methods and pooled.methods; table.csv prints them rounded).
# The perception stage (CNNs, PDVs) is cached on disk by its inputs: the three runs share it.
name: vpr_table1
experiment: vpr_table1
base_file: configs/vpr_small.yaml
axes:
  costs.image_cost: [2.0, 5.0, 10.0]
seeds: [0]            # the config's `seed` (the runner's seed 0)
chunk_size: 1         # one whole evaluation per checkpoint
