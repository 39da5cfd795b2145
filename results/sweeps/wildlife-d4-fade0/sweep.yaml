command: python -m pse_jax.sweep env=wildlife env.group=d4 env.noise=0,3,6,9 pse=pse
  pse.fade=0 seeds=8 progress=false
argv:
- env=wildlife
- env.group=d4
- env.noise=0,3,6,9
- pse=pse
- pse.fade=0
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '3'
  - '6'
  - '9'
level_key: env.noise
cells:
- name: env.noise=0
  group: 0
  values:
    env.noise: 0.0
- name: env.noise=3
  group: 0
  values:
    env.noise: 3.0
- name: env.noise=6
  group: 0
  values:
    env.noise: 6.0
- name: env.noise=9
  group: 0
  values:
    env.noise: 9.0
