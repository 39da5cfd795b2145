command: python -m pse_jax.sweep env=wildlife env.obs=egocentric env.noise=0,2,4,6,8
  alg.network=mpn pse=none seeds=8 progress=false
argv:
- env=wildlife
- env.obs=egocentric
- env.noise=0,2,4,6,8
- alg.network=mpn
- pse=none
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '2'
  - '4'
  - '6'
  - '8'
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
- name: env.noise=4
  group: 0
  values:
    env.noise: 4.0
- name: env.noise=6
  group: 0
  values:
    env.noise: 6.0
- name: env.noise=8
  group: 0
  values:
    env.noise: 8.0
