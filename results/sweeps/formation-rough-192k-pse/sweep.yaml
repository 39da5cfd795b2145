command: python -m pse_jax.sweep env=formation env.noise=2 env.terrain_seed=0 pse=pse
  total_steps=192000 seeds=8 progress=false
argv:
- env=formation
- env.noise=2
- env.terrain_seed=0
- pse=pse
- total_steps=192000
- seeds=8
- progress=false
swept: {}
level_key: env.noise
cells:
- name: single
  group: 0
  values: {}
