command: python -m pse_jax.sweep env=cooperative_navigation env.noise=0,2 pse=pse
  pse.images=2,4,all seeds=8 progress=false
argv:
- env=cooperative_navigation
- env.noise=0,2
- pse=pse
- pse.images=2,4,all
- seeds=8
- progress=false
swept:
  env.noise:
  - '0'
  - '2'
  pse.images:
  - '2'
  - '4'
  - all
level_key: env.noise
cells:
- name: env.noise=0+pse.images=2
  group: 0
  values:
    env.noise: 0.0
    pse.images: 2
- name: env.noise=2+pse.images=2
  group: 0
  values:
    env.noise: 2.0
    pse.images: 2
- name: env.noise=0+pse.images=4
  group: 1
  values:
    env.noise: 0.0
    pse.images: 4
- name: env.noise=2+pse.images=4
  group: 1
  values:
    env.noise: 2.0
    pse.images: 4
- name: env.noise=0+pse.images=all
  group: 2
  values:
    env.noise: 0.0
    pse.images: all
- name: env.noise=2+pse.images=all
  group: 2
  values:
    env.noise: 2.0
    pse.images: all
