command: python -m pse_jax.sweep env=formation env.noise=2 env.terrain_seed=0 pse=pse
  pse.trust=global,local total_steps=96000 seeds=8 progress=false
argv:
- env=formation
- env.noise=2
- env.terrain_seed=0
- pse=pse
- pse.trust=global,local
- total_steps=96000
- seeds=8
- progress=false
swept:
  pse.trust:
  - global
  - local
level_key: env.noise
cells:
- name: pse.trust=global
  group: 0
  values:
    pse.trust: global
- name: pse.trust=local
  group: 1
  values:
    pse.trust: local
