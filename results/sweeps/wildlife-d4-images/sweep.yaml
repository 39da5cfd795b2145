command: python -m pse_jax.sweep env=wildlife env.group=d4 env.noise=0,6 pse=pse pse.images=1,2,4,all
  seeds=8 progress=false
argv:
- env=wildlife
- env.group=d4
- env.noise=0,6
- pse=pse
- pse.images=1,2,4,all
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '6'
  pse.images:
  - '1'
  - '2'
  - '4'
  - all
level_key: env.noise
cells:
- name: env.noise=0+pse.images=1
  group: 0
  values:
    env.noise: 0.0
    pse.images: 1
- name: env.noise=6+pse.images=1
  group: 0
  values:
    env.noise: 6.0
    pse.images: 1
- name: env.noise=0+pse.images=2
  group: 1
  values:
    env.noise: 0.0
    pse.images: 2
- name: env.noise=6+pse.images=2
  group: 1
  values:
    env.noise: 6.0
    pse.images: 2
- name: env.noise=0+pse.images=4
  group: 2
  values:
    env.noise: 0.0
    pse.images: 4
- name: env.noise=6+pse.images=4
  group: 2
  values:
    env.noise: 6.0
    pse.images: 4
- name: env.noise=0+pse.images=all
  group: 3
  values:
    env.noise: 0.0
    pse.images: all
- name: env.noise=6+pse.images=all
  group: 3
  values:
    env.noise: 6.0
    pse.images: all
