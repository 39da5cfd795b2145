command: python -m pse_jax.sweep env=cooperative_navigation alg=qmix env.noise=0,2
  pse=da seeds=8 progress=false
argv:
- env=cooperative_navigation
- alg=qmix
- env.noise=0,2
- pse=da
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '2'
level_key: env.noise
cells:
- name: env.noise=0
  group: 0
  values:
    env.noise: 0.0
- name: env.noise=2
  group: 0
  values:
    env.noise: 2.0
