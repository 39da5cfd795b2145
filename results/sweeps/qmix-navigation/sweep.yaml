command: python -m pse_jax.sweep env=cooperative_navigation alg=qmix env.noise=0,2
  pse=pse,none,da seeds=8 progress=false
argv:
- env=cooperative_navigation
- alg=qmix
- env.noise=0,2
- pse=pse,none,da
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '2'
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
- name: env.noise=2+pse=pse
  group: 0
  values:
    env.noise: 2.0
    pse: pse
- name: env.noise=0+pse=none
  group: 1
  values:
    env.noise: 0.0
    pse: none
- name: env.noise=2+pse=none
  group: 1
  values:
    env.noise: 2.0
    pse: none
- name: env.noise=0+pse=da
  group: 2
  values:
    env.noise: 0.0
    pse: da
- name: env.noise=2+pse=da
  group: 2
  values:
    env.noise: 2.0
    pse: da
