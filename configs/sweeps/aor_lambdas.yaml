# Paper 2's robot terms: lambda1 (J_M weight) x lambda2 (J_E weight) x payload mass (kg of the
# hand body, an mjx.Model leaf), recomputed by MJX in one batched call per chunk; the IK of the
# planning viewpoints (JAX damped least squares on MJX kinematics) runs once per base placement.
# 3 x 3 x 3 = 27 runs, one group. Add `base_offset_x: [0.0, 0.05]` to axes to move the base.
name: aor_lambdas
experiment: aor
base:
  aor_config: configs/aor_small.yaml
  ik: {restarts: 4, iters: 100}
axes:
  lambda_m: [0.0, 0.05, 0.1]
  lambda_e: [0.0, 0.3, 0.6]
  payload_mass: [0.73, 1.5, 2.5]
seeds: 1
chunk_size: 27
