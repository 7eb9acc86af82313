"""Ravens (Zeng et al. 2020) re-created on PyBullet with ground-truth state (`RAVENS.md`):
`world` (a scene, its bodies and the floating suction cup), `goals` (Ravens' reward, ported),
`tasks` (each task's reset). The `ravens10` suite is being built from these parts; not yet
registered as a task set."""
