"""`companion keys MISSION --out DIR`: the fleet CA and per-agent / operator TLS material.

Writes (see :mod:`companion.mesh.security`): ``ca.pem`` (fleet CA certificate), ``ca.key`` (CA
private key: keep it offline), ``agent-<id>.pem`` / ``agent-<id>.key`` for every agent of
MISSION, ``<name>.pem`` / ``<name>.key`` for every ``[transport] operators`` name. Private keys
are mode 0600. Refuses to overwrite an existing file unless ``--force``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from companion.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``keys`` sub-command."""
    p = subparsers.add_parser(
        "keys",
        help="create the fleet CA and the agents' and operators' TLS certificates and keys",
        description=(
            "Create a certificate authority for the fleet of MISSION and one certificate and "
            "private key per agent (common name agent-<id>) and per [transport] operators name, "
            "for the authenticated mesh ([transport] security = \"tls\"). Files: ca.pem, ca.key "
            "(keep offline), agent-<id>.pem/.key, <operator>.pem/.key; keys are mode 0600."
        ),
    )
    p.add_argument("mission", help="mission file (TOML)")
    p.add_argument(
        "--out", type=Path, default=None, metavar="DIR",
        help="keys directory (default: the mission's [transport] keys_dir, relative to the "
        "mission file)",
    )  # fmt: skip
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.add_argument(
        "--days", type=int, default=365, metavar="N",
        help="validity of the certificates in days (default 365)",
    )  # fmt: skip
    p.set_defaults(func=handle)


def mission_keys_dir(mission: Any) -> Path:
    """The mission's ``[transport] keys_dir``, relative paths taken from the mission's folder."""
    folder = Path(mission.transport.keys_dir)
    return folder if folder.is_absolute() else Path(mission.path).parent / folder


def use_keys_dir(mission: Any, keys_dir: str | Path | None) -> None:
    """Turn the mesh of ``mission`` secure with the keys in ``keys_dir`` (the ``--keys`` option
    of run / ctl); None leaves the mission as it is."""
    if keys_dir is not None:
        mission.transport.security = "tls"
        mission.transport.keys_dir = str(Path(keys_dir).resolve())


def handle(args: argparse.Namespace) -> int:
    """Write the key material; print where."""
    from companion.config import load_mission
    from companion.mesh.security import generate_fleet_keys

    mission = load_mission(args.mission)
    if not 1 <= args.days <= 36500:
        raise UserError(f"--days: {args.days} out of range; use 1..36500")
    out = args.out if args.out is not None else mission_keys_dir(mission)
    ids = [int(a.id) for a in mission.agents]
    try:
        files = generate_fleet_keys(
            out, ids, list(mission.transport.operators), fleet=mission.mission.name,
            days=args.days, force=args.force,
        )  # fmt: skip
    except FileExistsError as exc:
        raise UserError(f"--out: {exc} exists; use --force to overwrite or another --out") from None
    except NotADirectoryError:
        raise UserError(f"--out: {out} is not a directory; give a directory") from None
    except OSError as exc:
        raise UserError(f"--out: {out}: {exc.strerror}; give a writable directory") from None
    print(
        f"companion keys: {len(files)} files in {out}: CA ca.pem (keep ca.key offline), "
        f"{len(ids)} agents agent-<id>.pem/.key, operators "
        + ", ".join(f"{o}.pem/.key" for o in mission.transport.operators)
    )
    return 0
