command: python -m pse_jax.sweep env=cooperative_navigation env.noise=2 env.noise_mean=0
  pse=pse,none,da seeds=8 progress=false
argv:
- env=cooperative_navigation
- env.noise=2
- env.noise_mean=0
- pse=pse,none,da
- seeds=8
- progress=false
swept:
  pse:
  - pse
  - none
  - da
level_key: env.noise
cells:
- name: pse=pse
  group: 0
  values:
    pse: pse
- name: pse=none
  group: 1
  values:
    pse: none
- name: pse=da
  group: 2
  values:
    pse: da
