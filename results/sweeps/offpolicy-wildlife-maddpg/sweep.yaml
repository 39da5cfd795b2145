command: python -m pse_jax.sweep env=wildlife alg=maddpg env.noise=0,6 pse=none,da,pse
  seeds=8 progress=false
argv:
- env=wildlife
- alg=maddpg
- env.noise=0,6
- pse=none,da,pse
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '6'
  pse:
  - none
  - da
  - pse
level_key: env.noise
cells:
- name: env.noise=0+pse=none
  group: 0
  values:
    env.noise: 0.0
    pse: none
- name: env.noise=6+pse=none
  group: 0
  values:
    env.noise: 6.0
    pse: none
- name: env.noise=0+pse=da
  group: 1
  values:
    env.noise: 0.0
    pse: da
- name: env.noise=6+pse=da
  group: 1
  values:
    env.noise: 6.0
    pse: da
- name: env.noise=0+pse=pse
  group: 2
  values:
    env.noise: 0.0
    pse: pse
- name: env.noise=6+pse=pse
  group: 2
  values:
    env.noise: 6.0
    pse: pse
