command: python -m pse_jax.sweep env=wildlife alg=qmix env.noise=0,6 pse=none,da seeds=8
  progress=false
argv:
- env=wildlife
- alg=qmix
- env.noise=0,6
- pse=none,da
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '6'
  pse:
  - none
  - da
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
