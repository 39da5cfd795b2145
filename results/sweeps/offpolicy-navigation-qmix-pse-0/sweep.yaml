command: python -m pse_jax.sweep env=cooperative_navigation alg=qmix env.noise=0 pse=pse
  seeds=8 progress=false
argv:
- env=cooperative_navigation
- alg=qmix
- env.noise=0
- pse=pse
- seeds=8
- progress=false
swept: {}
level_key: env.noise
cells:
- name: single
  group: 0
  values: {}
