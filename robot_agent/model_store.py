"""The robot's local model store: verified models by SHA-256, and which one is current.

Used by the agent's :class:`~robot_agent.model_receiver.DeployService` (which installs pushed models)
and by ``steerlab agent --model-store`` (which loads the current one at start).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

@dataclass
class InstalledModel:
    """A verified model in the store: ``<root>/models/<sha256>/<filename>`` plus its card."""

    sha256: str
    name: str
    path: str
    card: dict[str, Any]
    installed_at: float

    def to_dict(self) -> dict[str, Any]:
        return {"sha256": self.sha256, "name": self.name, "path": self.path, "installed_at": self.installed_at,
                "arch": self.card.get("arch"), "run": self.card.get("run")}


class ModelStore:
    """Verified models on the robot, and which one is current (survives agent restarts).

    Installing is a rename of an already verified file into ``models/<sha256>/``; ``current.json``
    is replaced atomically, so a crash mid-install never leaves a half-written current model.
    """

    def __init__(self, root: str | Any) -> None:
        from pathlib import Path

        self.root = Path(root)
        self.models = self.root / "models"
        self.tmp = self.root / "tmp"
        for p in (self.models, self.tmp):
            p.mkdir(parents=True, exist_ok=True)

    def _meta(self, sha: str) -> InstalledModel | None:
        meta = self.models / sha / "meta.json"
        try:
            d = json.loads(meta.read_text())
            return InstalledModel(d["sha256"], d["name"], str(self.models / sha / d["filename"]), d.get("card", {}),
                                  d["installed_at"])
        except (OSError, KeyError, ValueError):
            return None

    def install(self, part: Any, sha256_hex: str, name: str, filename: str, card: dict[str, Any]) -> InstalledModel:
        """Move a verified file into the store (the caller checked ``sha256_hex``)."""
        import os
        import time

        folder = self.models / sha256_hex
        folder.mkdir(parents=True, exist_ok=True)
        os.replace(part, folder / filename)
        meta = {"sha256": sha256_hex, "name": name, "filename": filename, "card": card, "installed_at": time.time()}
        _atomic_write(folder / "meta.json", json.dumps(meta))
        if card:
            _atomic_write(folder / "model_card.json", json.dumps(card))
        m = self._meta(sha256_hex)
        assert m is not None
        return m

    def relabel(self, sha256_hex: str, name: str, card: dict[str, Any]) -> InstalledModel:
        """Give an installed file a new name and card (one file can be pushed as several variants).

        ``openvino-bf16`` is the same ``model.onnx`` as fp32 with a card that says how to run it,
        so a push of it finds the file installed and only its card changes.
        """
        folder = self.models / sha256_hex
        meta = json.loads((folder / "meta.json").read_text())
        meta.update(name=name, card=card)
        _atomic_write(folder / "meta.json", json.dumps(meta))
        if card:
            _atomic_write(folder / "model_card.json", json.dumps(card))
        m = self._meta(sha256_hex)
        assert m is not None
        return m

    def get(self, sha256_hex: str) -> InstalledModel | None:
        return self._meta(sha256_hex)

    def list(self) -> list[InstalledModel]:
        found = [self._meta(p.name) for p in self.models.iterdir() if p.is_dir()]
        return sorted((m for m in found if m is not None), key=lambda m: m.installed_at)

    def current(self) -> InstalledModel | None:
        try:
            sha = json.loads((self.root / "current.json").read_text())["sha256"]
        except (OSError, KeyError, ValueError):
            return None
        return self._meta(sha)

    def set_current(self, sha256_hex: str) -> None:
        _atomic_write(self.root / "current.json", json.dumps({"sha256": sha256_hex}))


def _atomic_write(path: Any, text: str) -> None:
    import os

    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
