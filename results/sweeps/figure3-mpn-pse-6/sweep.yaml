command: python -m pse_jax.sweep env=wildlife env.obs=egocentric env.noise=6 alg.network=mpn
  pse=pse seeds=8 progress=false
argv:
- env=wildlife
- env.obs=egocentric
- env.noise=6
- alg.network=mpn
- pse=pse
- seeds=8
- progress=false
swept: {}
level_key: env.noise
cells:
- name: single
  group: 0
  values: {}
