command: python -m pse_jax.sweep env=formation env.noise=2 env.terrain_seed=0 pse=none,pse
  total_steps=96000 seeds=8 progress=false
argv:
- env=formation
- env.noise=2
- env.terrain_seed=0
- pse=none,pse
- total_steps=96000
- seeds=8
- progress=false
swept:
  pse:
  - none
  - pse
level_key: env.noise
cells:
- name: pse=none
  group: 0
  values:
    pse: none
- name: pse=pse
  group: 1
  values:
    pse: pse
