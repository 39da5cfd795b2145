command: python -m pse_jax.sweep env=wildlife env.group=c4 env.noise=6,9 pse=pse pse.fade=0
  seeds=8 progress=false
argv:
- env=wildlife
- env.group=c4
- env.noise=6,9
- pse=pse
- pse.fade=0
- seeds=8
- progress=false
swept:
  env.noise:
  - '6'
  - '9'
level_key: env.noise
cells:
- name: env.noise=6
  group: 0
  values:
    env.noise: 6.0
- name: env.noise=9
  group: 0
  values:
    env.noise: 9.0
