# Paper 2's Tables I and II as a sweep: every run is one whole `python -m experiments.aor`
# evaluation (avr/sweep/aor_table1_exp.py: avr.aor.pipeline.evaluate with the runner's key,
# lambda and NVP's class-error cost tuned on the tuning seeds, then every method), its columns
# <mug|bottle|handlebottle|glasses|all>.<method>.<belief|steps|torque|accuracy|e_loc_cm|
# e_ori_deg|torque_per_scan> and lambda_scale, nvp_wrong_cost, matched_scan_cost.
# Any key of configs/aor_small.yaml is an axis; here the energy weight lambda_2 around its 0.3.
# The row proposed.lambda_e = 0.3, seed 0 IS the runner's tables:
#   python -m experiments.aor --config configs/aor_small.yaml --out DIR   (summary.json's
#   objects and all_targets rows; table1.csv / table2.csv print the same per object).
# The perception, scene and viewpoint-table stages are cached on disk: the runs share them.
name: aor_table1
experiment: aor_table1
base_file: configs/aor_small.yaml
axes:
  proposed.lambda_e: [0.15, 0.3, 0.6]
seeds: [0]            # the config's `seed` (the runner's seed 0)
chunk_size: 1         # one whole evaluation per checkpoint
