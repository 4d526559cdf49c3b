"""SphereVLAD(++) model files: one TorchScript archive with the projection inside and metadata beside it.

The archive's ``forward(points (N, 3) float) -> (D,)`` projects and encodes one submap, so every consumer
projects points the same way; ``encode_panoramas(x [B, 1, 2b, 2b]) -> [B, D]`` encodes a batch of
panoramas, ``project(points) -> (2b, 2b)`` exposes the projection and ``soft_assignments(x) -> [B, 32, N]``
the NetVLAD assignments (for the SNR diagnostic). ``metadata.json`` in the archive's ``_extra_files`` holds
the model name, bandwidth, radius, normalisation, descriptor size, training data and command, package
version and the sha256 of the weights; `load_model` checks all of it against the archive.

Security: a TorchScript file is a program, not just data: loading one runs the code inside it. Load model
files only from trusted sources (the files shipped with this package, or ones you exported yourself).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import datetime
import hashlib
import json
import math
import os
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from spherevlad_ros import __version__
from spherevlad_ros.core.threads import set_torch_threads
from spherevlad_ros.errors import ModelFileError
from spherevlad_ros.model.network import MODEL_NAMES, SphereVLADNet, build_model
from spherevlad_ros.model.projection import ProjectionConfig, as_points_array, project_tensor
from spherevlad_ros.model.ring_key import RingSpectrum, append_ring_features

FORMAT = "spherevlad_ros.model/1"
METADATA_FILE = "metadata.json"
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
_REQUIRED = {
    "format": str,
    "name": str,
    "bandwidth": int,
    "radius": float,
    "normalisation": str,
    "descriptor_dim": int,
    "training": dict,
    "version": str,
    "weights_sha256": str,
    "state_keys": list,
}


@contextlib.contextmanager
def _quiet_jit() -> Iterator[None]:
    """Silence torch's TorchScript deprecation warnings: the file format is a deliberate project choice."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*torch\.jit\..* is deprecated", category=DeprecationWarning)
        yield


class ScriptedSphereVlad(nn.Module):
    """What a model file holds: the network plus its projection settings (scripted on export).

    With `ring_key_weight` w > 0 the descriptor is the network's followed by the panorama's ring key at weight w,
    and with a `ring_spectrum` by its ring spectrum (`model.ring_key.append_ring_features`): a unit vector of 512
    + 2b (+ rings * harmonics) values, as roll invariant as the network's.
    """

    def __init__(
        self,
        net: nn.Module,
        projection: ProjectionConfig,
        ring_key_weight: float = 0.0,
        ring_spectrum: RingSpectrum | None = None,
    ):
        super().__init__()
        self.net = net
        self.ring_key_weight = float(ring_key_weight)
        self.spectrum_weight = ring_spectrum.weight if ring_spectrum is not None else 0.0
        self.spectrum_rings = ring_spectrum.rings if ring_spectrum is not None else 1
        self.spectrum_harmonics = ring_spectrum.harmonics if ring_spectrum is not None else 1
        self.bandwidth = int(projection.bandwidth)
        self.radius = float(projection.radius)
        self.normalisation = str(projection.normalisation)
        self.voxel = float(projection.voxel)
        self.subcolumns = int(projection.subcolumns)
        self.canonical_yaw = bool(projection.canonical_yaw)
        self.canonical_harmonic = int(projection.canonical_harmonic)
        self.signal = str(projection.signal)
        self.height_offset = float(projection.height_offset)
        self.height_span = float(projection.height_span)

    @torch.jit.export
    def project(self, points: torch.Tensor) -> torch.Tensor:
        """Panorama (2b, 2b) of points (N, >=3) (extra columns ignored, float32)."""
        return project_tensor(
            points.to(torch.float32),
            self.bandwidth,
            self.radius,
            self.normalisation,
            self.voxel,
            self.subcolumns,
            self.canonical_yaw,
            self.canonical_harmonic,
            self.signal,
            self.height_offset,
            self.height_span,
        )

    @torch.jit.export
    def encode_panoramas(self, panoramas: torch.Tensor) -> torch.Tensor:
        """Descriptors [B, D] of panoramas [B, 1, 2b, 2b] (D = 512, plus 2b with the ring key, plus rings *
        harmonics with the ring spectrum)."""
        descriptors = self.net(panoramas)
        if self.ring_key_weight <= 0.0 and self.spectrum_weight <= 0.0:
            return descriptors
        return append_ring_features(
            descriptors,
            panoramas,
            self.ring_key_weight,
            self.spectrum_weight,
            self.spectrum_rings,
            self.spectrum_harmonics,
        )

    @torch.jit.export
    def soft_assignments(self, panoramas: torch.Tensor) -> torch.Tensor:
        """NetVLAD soft assignments [B, K, N] of panoramas [B, 1, 2b, 2b]."""
        return self.net.soft_assignments(panoramas)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Descriptor (D,) of one submap given as points (N, 3) in its gravity-aligned frame."""
        panorama = self.project(points)
        return self.encode_panoramas(panorama.unsqueeze(0).unsqueeze(0))[0]


def weights_sha256(tensors: dict[str, torch.Tensor], keys: Sequence[str]) -> str:
    """sha256 over the named tensors in the given order (name, dtype, shape and bytes of each)."""
    digest = hashlib.sha256()
    for key in keys:
        tensor = tensors[key].detach().to("cpu").contiguous()
        digest.update(f"{key}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def _module_tensors(module: nn.Module) -> dict[str, torch.Tensor]:
    tensors = dict(module.named_parameters())
    tensors.update(dict(module.named_buffers()))
    return tensors


def _check_export(
    model: nn.Module,
    name: str,
    projection: ProjectionConfig,
    ring_key_weight: float,
    ring_spectrum: RingSpectrum | None,
) -> None:
    """ValueError unless `export_model` can write these arguments as one consistent file."""
    if not math.isfinite(ring_key_weight) or ring_key_weight < 0.0:
        raise ValueError(f"ring_key_weight must be a finite number >= 0, got {ring_key_weight}")
    if ring_spectrum is not None:
        ring_spectrum.check(projection.bandwidth)
    if name not in MODEL_NAMES:
        raise ValueError(f"unknown model name {name!r}; choose one of {MODEL_NAMES}")
    if getattr(model, "bandwidth", projection.bandwidth) != projection.bandwidth:
        raise ValueError(f"projection bandwidth {projection.bandwidth} != model bandwidth {model.bandwidth}")
    if bool(getattr(model, "use_attention", name == "spherevlad++")) != (name == "spherevlad++"):
        raise ValueError(f"model name {name!r} does not match the network (spherevlad++ is the one with attention)")


def export_model(
    model: SphereVLADNet,
    path: str | Path,
    *,
    name: str,
    projection: ProjectionConfig | None = None,
    training: dict | None = None,
    ring_key_weight: float = 0.0,
    ring_spectrum: RingSpectrum | None = None,
) -> dict:
    """Script `model` (eval mode, CPU) with its projection into one file at `path`; return the metadata.

    `training` describes where the weights come from (e.g. {"data": ..., "command": ..., "epochs": ...}); it
    must be JSON-serialisable. `ring_key_weight` > 0 appends the panorama's ring key to the descriptor, and
    `ring_spectrum` its ring spectrum (`ScriptedSphereVlad`). The file is written atomically.
    """
    projection = projection or ProjectionConfig(bandwidth=getattr(model, "bandwidth", 32))
    ring_key_weight = float(ring_key_weight)
    _check_export(model, name, projection, ring_key_weight, ring_spectrum)
    net = copy.deepcopy(model).to("cpu").eval()
    if isinstance(net, SphereVLADNet):
        net = net.for_inference()
    state_keys = list(net.state_dict().keys())
    dim = int(getattr(net, "descriptor_dim", 512)) + (2 * projection.bandwidth if ring_key_weight else 0)
    dim += ring_spectrum.dim if ring_spectrum is not None else 0
    wrapper = ScriptedSphereVlad(net, projection, ring_key_weight, ring_spectrum).eval()
    with _quiet_jit():
        scripted = torch.jit.script(wrapper)
    tensors = {k.removeprefix("net."): v for k, v in _module_tensors(scripted).items()}
    metadata = {
        "format": FORMAT,
        "name": name,
        "bandwidth": projection.bandwidth,
        "radius": projection.radius,
        "normalisation": projection.normalisation,
        "voxel": projection.voxel,
        "subcolumns": projection.subcolumns,
        "canonical_yaw": projection.canonical_yaw,
        "canonical_harmonic": projection.canonical_harmonic,
        "signal": projection.signal,
        "height_offset": projection.height_offset,
        "height_span": projection.height_span,
        "variant": str(getattr(net, "variant", "official")),
        "descriptor_dim": dim,
        "ring_key_weight": ring_key_weight,
        "ring_spectrum": ring_spectrum.to_dict() if ring_spectrum is not None else None,
        "attention": bool(getattr(net, "use_attention", name == "spherevlad++")),
        "batch_norm": any(isinstance(m, nn.BatchNorm3d) for m in net.modules()),
        "training": dict(training or {}),
        "version": __version__,
        "torch_version": torch.__version__,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "weights_sha256": weights_sha256(tensors, state_keys),
        "state_keys": state_keys,
    }
    try:
        payload = json.dumps(metadata, sort_keys=True)
    except TypeError as exc:
        raise ValueError(f"training metadata must be JSON-serialisable: {exc}") from exc
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with _quiet_jit():
            torch.jit.save(scripted, tmp, _extra_files={METADATA_FILE: payload})
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600; a model file is meant to be read by others
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return metadata


def export_untrained_model(path: str | Path, name: str = "spherevlad++", seed: int = 0, *, bandwidth: int = 32) -> dict:
    """Export a randomly initialised network (reproducible from `seed`): a stand-in until trained files ship."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = build_model(name, bandwidth)
    training = {"data": "none (random initialisation)", "command": "export_untrained_model", "seed": int(seed)}
    return export_model(net, path, name=name, projection=ProjectionConfig(bandwidth=bandwidth), training=training)


def default_model_path(name: str = "spherevlad++") -> Path:
    """Where the shipped model file of `name` lives: spherevlad_ros/models/<name>.pt (may not exist yet)."""
    if name not in MODEL_NAMES:
        raise ValueError(f"unknown model name {name!r}; choose one of {MODEL_NAMES}")
    return MODELS_DIR / f"{name}.pt"


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """ "auto" (CUDA when available, else CPU), "cpu", "cuda" or "cuda:N"; ValueError when unavailable."""
    text = str(device).strip().lower()
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(text)
    except RuntimeError as exc:
        raise ValueError(f"invalid device {device!r}: use auto, cpu, cuda or cuda:N") from exc
    if resolved.type == "cpu":
        return resolved
    if resolved.type != "cuda":
        raise ValueError(f"unsupported device {device!r}: use auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    if resolved.index is not None and resolved.index >= torch.cuda.device_count():
        raise ValueError(f"device {device!r} requested but only {torch.cuda.device_count()} CUDA device(s) exist")
    return resolved


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _check_metadata(metadata: dict, path: Path) -> None:
    for key, kind in _REQUIRED.items():
        if key not in metadata:
            raise ModelFileError(f"{path}: metadata lacks {key!r}")
        value = metadata[key]
        ok = (
            isinstance(value, (int, float)) and not isinstance(value, bool)
            if kind is float
            else isinstance(value, kind)
        )
        if kind is int and isinstance(value, bool):
            ok = False
        if not ok:
            raise ModelFileError(f"{path}: metadata {key!r} should be {kind.__name__}, got {value!r}")
    if metadata["format"] != FORMAT:
        raise ModelFileError(f"{path}: unsupported model file format {metadata['format']!r} (expected {FORMAT})")
    if metadata["name"] not in MODEL_NAMES:
        raise ModelFileError(f"{path}: unknown model name {metadata['name']!r}")
    ring = metadata.get("ring_key_weight", 0.0)
    if isinstance(ring, bool) or not isinstance(ring, (int, float)) or not ring >= 0.0 or not math.isfinite(ring):
        raise ModelFileError(f"{path}: metadata 'ring_key_weight' should be a number >= 0, got {ring!r}")
    try:
        projection = projection_from_metadata(metadata)
    except (ValueError, TypeError) as exc:
        raise ModelFileError(f"{path}: invalid projection metadata: {exc}") from exc
    try:
        spectrum = spectrum_from_metadata(metadata)
        if spectrum is not None:
            spectrum.check(projection.bandwidth)
    except (ValueError, TypeError) as exc:
        raise ModelFileError(f"{path}: invalid metadata 'ring_spectrum': {exc}") from exc


def spectrum_from_metadata(metadata: dict) -> RingSpectrum | None:
    """The ring spectrum a model file's metadata describes (None: none, as in files written before it existed)."""
    value = metadata.get("ring_spectrum")
    return None if value is None else RingSpectrum.from_dict(value)


_PROJECTION_KEYS = tuple(f.name for f in dataclasses.fields(ProjectionConfig))
"""Projection settings a model file's metadata and its archive both hold (ProjectionConfig's fields)."""
_PROJECTION_DEFAULTS = {
    f.name: f.default
    for f in dataclasses.fields(ProjectionConfig)
    if f.name not in ("bandwidth", "radius", "normalisation")
}
"""What a file written before a setting existed projects with (the settings every file has are left out)."""


def projection_from_metadata(metadata: dict) -> ProjectionConfig:
    """The projection a model file's metadata describes (entries older files lack take `_PROJECTION_DEFAULTS`)."""
    values = {key: metadata.get(key, _PROJECTION_DEFAULTS.get(key)) for key in _PROJECTION_KEYS}
    for key in ("voxel", "height_offset", "height_span"):
        if isinstance(values[key], bool) or not isinstance(values[key], (int, float)):
            raise ValueError(f"{key} should be a number, got {values[key]!r}")
        values[key] = float(values[key])
    if isinstance(values["subcolumns"], bool) or not isinstance(values["subcolumns"], int):
        raise ValueError(f"subcolumns should be an integer, got {values['subcolumns']!r}")
    return ProjectionConfig(**values)  # ProjectionConfig refuses a canonical_yaw that is not a bool


class LoadedModel:
    """A verified model file on a device: encode submaps (numpy) or panoramas (torch) into descriptors."""

    def __init__(self, module: torch.jit.ScriptModule, metadata: dict, device: torch.device, path: Path, file_sha: str):
        self.module = module
        self.metadata = metadata
        self.device = device
        self.path = path
        self.file_sha256 = file_sha
        self.sha256: str = metadata["weights_sha256"]
        self.name: str = metadata["name"]
        self.dim: int = int(metadata["descriptor_dim"])
        self.projection = projection_from_metadata(metadata)
        self.variant: str = str(metadata.get("variant", "official"))
        self.ring_key_weight = float(metadata.get("ring_key_weight", 0.0))
        self.ring_spectrum = spectrum_from_metadata(metadata)
        # what makes descriptors comparable: the weights AND the projection (same weights, other radius: other space)
        p = self.projection
        settings = f"{self.sha256}|b={p.bandwidth}|r={p.radius!r}|{p.normalisation}"
        if p.voxel or self.variant != "official" or p.subcolumns != 1:  # older files keep their identity
            settings += f"|v={p.voxel!r}|{self.variant}|s={p.subcolumns}"
        if p.canonical_yaw:
            settings += "|canonical_yaw"
        if p.canonical_harmonic:
            settings += f"|h={p.canonical_harmonic}"
        if p.signal != "range":
            settings += f"|signal={p.signal}|{p.height_offset!r}|{p.height_span!r}"
        if self.ring_key_weight:
            settings += f"|ring_key={self.ring_key_weight!r}"
        if self.ring_spectrum is not None:
            spectrum = self.ring_spectrum
            settings += f"|ring_spectrum={spectrum.weight!r},{spectrum.rings},{spectrum.harmonics}"
        self.identity: str = hashlib.sha256(settings.encode()).hexdigest()

    def __repr__(self) -> str:
        return f"LoadedModel({self.name!r}, {str(self.path)!r}, device={self.device}, sha256={self.sha256[:12]})"

    def _points_tensor(self, points: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(as_points_array(points)).to(self.device)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Panorama (2b, 2b) float32 of points (N, 3), exactly as the model sees it."""
        with torch.inference_mode():
            return self.module.project(self._points_tensor(points)).cpu().numpy()

    def encode_points(self, points: np.ndarray) -> np.ndarray:
        """Descriptor (D,) float32 of one submap (N, 3); an empty cloud gives the all -1 panorama's descriptor."""
        with torch.inference_mode():
            return self.module(self._points_tensor(points)).cpu().numpy().astype(np.float32, copy=False)

    def encode_batch(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        """Descriptors (B, D) float32 of several submaps, encoded in one batch."""
        if len(clouds) == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        with torch.inference_mode():
            panoramas = torch.stack([self.module.project(self._points_tensor(c)) for c in clouds]).unsqueeze(1)
            return self.module.encode_panoramas(panoramas).cpu().numpy().astype(np.float32, copy=False)

    def encode_panoramas(self, panoramas: torch.Tensor) -> torch.Tensor:
        """Descriptors [B, D] of panoramas [B, 1, 2b, 2b] (moved to the model's device)."""
        size = 2 * self.projection.bandwidth
        if panoramas.dim() != 4 or tuple(panoramas.shape[1:]) != (1, size, size):
            raise ValueError(f"panoramas must have shape [B, 1, {size}, {size}], got {tuple(panoramas.shape)}")
        with torch.inference_mode():
            return self.module.encode_panoramas(panoramas.to(self.device, torch.float32))

    def soft_assignments(self, panoramas: torch.Tensor) -> torch.Tensor:
        """NetVLAD soft assignments [B, K, N] of panoramas [B, 1, 2b, 2b]."""
        with torch.inference_mode():
            return self.module.soft_assignments(panoramas.to(self.device, torch.float32))


def load_model(
    path: str | Path,
    device: str | torch.device = "auto",
    threads: int | None = None,
    *,
    expected_name: str | None = None,
    expected_sha256: str | None = None,
) -> LoadedModel:
    """Load and verify a model file (see the module docstring: TorchScript runs code, trust your source).

    `threads` sets torch's intra-op thread count for the whole process. Raises ModelFileError when the file
    is missing, corrupt, lacks metadata, or its metadata disagrees with the archive or with `expected_*`.
    """
    path = Path(path)
    target = resolve_device(device)
    set_torch_threads(threads)
    if not path.is_file():
        raise ModelFileError(f"model file {path} does not exist")
    extra = {METADATA_FILE: ""}
    try:
        with _quiet_jit():
            module = torch.jit.load(str(path), map_location=target, _extra_files=extra)
    except Exception as exc:  # torch raises RuntimeError/ValueError/zip errors for damaged archives
        raise ModelFileError(f"{path} is not a readable TorchScript model file: {exc}".splitlines()[0]) from exc
    raw = extra[METADATA_FILE]
    if not raw:
        raise ModelFileError(f"{path} has no {METADATA_FILE}: not a spherevlad_ros model file")
    try:
        metadata = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{path}: {METADATA_FILE} is not valid JSON: {exc}") from exc
    if not isinstance(metadata, dict):
        raise ModelFileError(f"{path}: {METADATA_FILE} is not a JSON object")
    _check_metadata(metadata, path)
    for method in ("project", "encode_panoramas", "soft_assignments"):
        if not hasattr(module, method):
            raise ModelFileError(f"{path}: archive lacks the {method}() method")
    for key in _PROJECTION_KEYS:
        stored = getattr(module, key, _PROJECTION_DEFAULTS.get(key))
        wanted = metadata.get(key, _PROJECTION_DEFAULTS.get(key))
        if key in ("radius", "voxel", "height_offset", "height_span"):
            same = stored is not None and math.isclose(stored, wanted)
        else:
            same = stored == wanted
        if not same:
            raise ModelFileError(f"{path}: metadata {key}={wanted!r} but the archive projects with {stored!r}")
    tensors = {k.removeprefix("net."): v for k, v in _module_tensors(module).items()}
    missing = [k for k in metadata["state_keys"] if k not in tensors]
    if missing:
        raise ModelFileError(f"{path}: archive lacks weights {missing[:3]} listed in its metadata")
    if weights_sha256(tensors, metadata["state_keys"]) != metadata["weights_sha256"]:
        raise ModelFileError(f"{path}: weights do not match the sha256 in its metadata (file altered?)")
    if expected_name is not None and metadata["name"] != expected_name:
        raise ModelFileError(f"{path} holds model {metadata['name']!r}, expected {expected_name!r}")
    if expected_sha256 is not None and metadata["weights_sha256"] != expected_sha256:
        raise ModelFileError(f"{path} holds weights {metadata['weights_sha256'][:12]}, expected {expected_sha256[:12]}")
    module.eval()
    loaded = LoadedModel(module, metadata, target, path, _file_sha256(path))
    try:
        # two runs: TorchScript's profiling executor optimises on the second call, so pay that here
        loaded.encode_points(np.zeros((0, 3), dtype=np.float32))
        probe = loaded.encode_points(np.zeros((0, 3), dtype=np.float32))
    except Exception as exc:  # the archive's code failed to run: as unusable as a corrupt file
        raise ModelFileError(f"{path}: model failed to run: {exc}".splitlines()[0]) from exc
    if probe.shape != (loaded.dim,):
        raise ModelFileError(f"{path}: model returns shape {probe.shape}, metadata says ({loaded.dim},)")
    return loaded


def rescript_model(src: str | Path, dst: str | Path | None = None) -> dict:
    """Export the weights, projection and training record of model file `src` again with this version's code.

    A model file carries the network code it was scripted with; this gives a file that runs the current one (for
    example after a speed-up of the spherical core) with the same weights (same `weights_sha256`). Writes `dst`
    (default: `src`, atomically) and returns the new metadata.
    """
    old = load_model(src, device="cpu")
    meta = old.metadata
    net = build_model(
        meta["name"],
        int(meta["bandwidth"]),
        batch_norm=bool(meta["batch_norm"]),
        attention=bool(meta["attention"]),
        variant=str(meta.get("variant", "official")),
    )
    tensors = {k.removeprefix("net."): v for k, v in old.module.state_dict().items()}
    net.load_state_dict({k: tensors[k] for k in net.state_dict()})
    new = export_model(
        net.eval(),
        src if dst is None else dst,
        name=meta["name"],
        projection=projection_from_metadata(meta),
        training=meta.get("training", {}),
        ring_key_weight=float(meta.get("ring_key_weight", 0.0)),
        ring_spectrum=old.ring_spectrum,
    )
    if new["weights_sha256"] != meta["weights_sha256"]:
        raise ModelFileError(f"re-scripting {src} changed its weights: {meta['weights_sha256'][:12]} -> "
                             f"{new['weights_sha256'][:12]}")  # fmt: skip
    return new
