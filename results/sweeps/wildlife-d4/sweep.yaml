command: python -m pse_jax.sweep env=wildlife env.group=d4 env.noise=0,3,6,9 pse=pse,none,da
  seeds=8 progress=false
argv:
- env=wildlife
- env.group=d4
- env.noise=0,3,6,9
- pse=pse,none,da
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '3'
  - '6'
  - '9'
  pse:
  - pse
  - none
  - da
level_key: env.noise
cells:
- name: env.noise=0+pse=pse
  group: 0
  values:
    env.noise: 0.0
    pse: pse
- name: env.noise=3+pse=pse
  group: 0
  values:
    env.noise: 3.0
    pse: pse
- name: env.noise=6+pse=pse
  group: 0
  values:
    env.noise: 6.0
    pse: pse
- name: env.noise=9+pse=pse
  group: 0
  values:
    env.noise: 9.0
    pse: pse
- name: env.noise=0+pse=none
  group: 1
  values:
    env.noise: 0.0
    pse: none
- name: env.noise=3+pse=none
  group: 1
  values:
    env.noise: 3.0
    pse: none
- name: env.noise=6+pse=none
  group: 1
  values:
    env.noise: 6.0
    pse: none
- name: env.noise=9+pse=none
  group: 1
  values:
    env.noise: 9.0
    pse: none
- name: env.noise=0+pse=da
  group: 2
  values:
    env.noise: 0.0
    pse: da
- name: env.noise=3+pse=da
  group: 2
  values:
    env.noise: 3.0
    pse: da
- name: env.noise=6+pse=da
  group: 2
  values:
    env.noise: 6.0
    pse: da
- name: env.noise=9+pse=da
  group: 2
  values:
    env.noise: 9.0
    pse: da
