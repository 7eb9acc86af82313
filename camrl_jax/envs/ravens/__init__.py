"""Ravens (Zeng et al. 2020) re-created on PyBullet with ground-truth state (`RAVENS.md`, README
"Ravens"): `world` (a scene, its bodies, the floating suction and spatula), `goals` (Ravens'
reward, ported), `scene`, `bodies`, `tasks` and `piles` (the ten tasks' resets), `obs`, `env`
(one task as a gymnasium env), `oracle`, and `suite` (the `ravens10` task set)."""
