"""Write the bundled standing controller configs/controllers/stand.json from
`physcap_jax.control.presets.stand` (vondrak18, 1.75 m, 75 kg, flat ground).

    python scripts/build_stand.py            # writes configs/controllers/stand.json

Deterministic: the preset is computed from the body model alone.
"""

from __future__ import annotations

from pathlib import Path

from physcap_jax.app.controller import WorldSpec, controller_file
from physcap_jax.control.presets import stand
from physcap_jax.io.controller import save_controller

OUT = Path(__file__).resolve().parents[1] / "configs" / "controllers" / "stand.json"


def main() -> None:
    structure, params = stand("vondrak18")
    cf = controller_file(structure, params, WorldSpec(), names=["stand"], source=str(OUT))
    save_controller(OUT, cf)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
