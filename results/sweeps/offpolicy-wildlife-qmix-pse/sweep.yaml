command: python -m pse_jax.sweep env=wildlife alg=qmix env.noise=0,6 pse=pse seeds=8
  progress=false
argv:
- env=wildlife
- alg=qmix
- env.noise=0,6
- pse=pse
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '6'
level_key: env.noise
cells:
- name: env.noise=0
  group: 0
  values:
    env.noise: 0.0
- name: env.noise=6
  group: 0
  values:
    env.noise: 6.0
