"""Running a trained policy: a stage-II checkpoint turns observations into a 54-step chunk.

`LocalPolicy` runs the model in this process; `PolicyServer` serves one over a websocket (msgpack frames, as
the reference policy server does) and `RemotePolicy` is its client. Local and remote share the `Policy`
interface, so the rig runs a policy in-process or on a GPU box without changing its code.

An observation is what the rig has at the current tick:

    images   {view: (M + 1, H, W, 3) uint8 RGB}  per view the M memory frames (the preset's memory_frames,
                                              `memory_stride` frames apart, oldest first), then the current one
    state    (16,) float                      observation.state in dataset units
    task     str                              the task name (its caption embedding is cached)

and a chunk holds `action` (H, 7), `force` (H, 3) and `state` (H, 16) in dataset units. The backbone runs once
per chunk; its per-layer states are reused by every denoising step of the action expert.

On the wire everything is data: msgpack maps whose arrays travel as dtype + shape + bytes (object dtypes are
refused), never pickle. A server on loopback serves whoever connects from this machine (but not a web page: a
browser's Origin header is refused); one bound to any other interface needs an access token, which the client
sends as `Authorization: Bearer <token>` in the websocket handshake and the server checks before anything is
served. The token travels in clear text over ws://: keep such a server on a trusted network, or behind TLS.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import hmac
import ipaddress
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class Observation:
    images: dict[str, np.ndarray]  # view -> (M + 1, H, W, 3) uint8: memory frames, then the current frame
    state: np.ndarray  # (16,)
    task: str


@dataclass
class Chunk:
    action: np.ndarray  # (H, 7)
    force: np.ndarray  # (H, 3); NaN from a policy trained without the force target (vision-only, no-reg)
    state: np.ndarray  # (H, 16)
    latency_s: float = 0.0  # time the policy took to produce it


@dataclass(frozen=True)
class PolicySpec:
    """What a policy needs to be given: which views, how many memory frames how far apart; and who it is."""

    views: tuple[str, ...]  # the image streams of an observation (backbone views, then tactile if late-fused)
    memory_frames: int
    memory_stride: int  # control ticks between memory frames
    horizon: int  # actions per chunk
    checkpoint: str  # the checkpoint's identity (`<run>/step_NNNNNN`), recorded with every trial

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicySpec:
        return cls(
            views=tuple(str(v) for v in data["views"]),
            memory_frames=int(data["memory_frames"]),
            memory_stride=int(data["memory_stride"]),
            horizon=int(data["horizon"]),
            checkpoint=str(data["checkpoint"]),
        )


@runtime_checkable
class Policy(Protocol):
    @property
    def spec(self) -> PolicySpec: ...

    def predict(self, observation: Observation) -> Chunk: ...


class LocalPolicy:
    """A stage-II checkpoint in this process (CPU or a GPU)."""

    def __init__(
        self,
        checkpoint: Path,
        *,
        device: str = "cpu",
        denoise_steps: int = 10,
        noise: float = 1.0,
        vae_path: Path | None = None,
        cache_dir: Path | None = None,
        seed: int = 0,
    ) -> None:
        import torch

        from train.checkpoints import checkpoint_identity, resolve_checkpoint
        from train.data import CaptionCache, Normalizer
        from train.loop import checkpoint_vae, config_from_dict, read_checkpoint
        from train.model import VTAM
        from train.vae import load_vae

        folder = resolve_checkpoint(checkpoint)
        weights, description = read_checkpoint(
            folder, ema=True
        )  # the averaged weights where the run kept them
        if description.get("stage") != 2:
            raise ValueError(
                f"{folder} is a stage-{description.get('stage')} checkpoint; a policy needs stage 2"
            )
        config = config_from_dict(description["config"], source=folder)
        # a learned VAE travels inside the checkpoint; LTX-Video's is named by the caller (or the run's path)
        vae_path = vae_path or checkpoint_vae(folder)
        if vae_path is not None:
            config = dataclasses.replace(config, vae_path=vae_path)
        self.config = config
        if config.threads:
            # as in training (the preset's `threads`): on a shared 2-core machine the cpu preset's chunk took
            # 282 ms with one thread and 9.4 s with two, their spin-waits starved by the rig's own threads
            torch.set_num_threads(config.threads)
        self.model = VTAM(config)
        self.model.load_state_dict(weights)
        self.model.eval().to(device)
        self.vae = load_vae(config).to(device)
        self.normalizer = Normalizer.from_dict(description["normalizer"])
        self.captions = CaptionCache(config, cache_dir or folder / "captions")
        self.device = device
        self.denoise_steps = denoise_steps
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"the sampler's noise scale must be in [0, 1], got {noise}")
        self.noise = noise  # the scale of the sampler's starting noise (VTAM.predict_chunk)
        self.seed = seed
        self.generator = torch.Generator(device=device).manual_seed(seed)
        views = list(config.data.views)
        if config.data.tactile_at_action_head:
            views.append("tactile")
        self.views = views
        self._spec = PolicySpec(
            views=tuple(views),
            memory_frames=config.data.memory_frames,
            memory_stride=config.data.memory_stride,
            horizon=config.data.action_horizon,
            checkpoint=checkpoint_identity(folder),
        )

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def predict(self, observation: Observation) -> Chunk:
        import torch

        from train.data import resize_frames, to_vae_range

        t0 = time.perf_counter()
        d, m = self.config.data, self.config.model
        memory = d.memory_frames
        latents = []
        with torch.no_grad():
            # as in training: memory frames and the current frame each encoded as a 1-frame clip (a causal
            # VAE's first latent frame sees only the first frame); the rest of the future chunk is noise
            encoded: dict[str, torch.Tensor] = {}
            for view in self.views:
                frames = observation.images.get(view)
                if frames is None:
                    raise ValueError(
                        f"the observation has no {view!r} images; this policy needs {self.views}"
                    )
                x = torch.as_tensor(np.asarray(frames)).permute(0, 3, 1, 2)  # (M + 1, 3, H, W)
                if x.shape[0] != memory + 1:
                    raise ValueError(
                        f"{view}: {x.shape[0]} frames given; the policy takes {memory} memory frames + the current one"
                    )
                x = to_vae_range(resize_frames(x, d.height, d.width)).permute(1, 0, 2, 3)[None]
                encoded[view] = self.vae.encode_frames(x.to(self.device))  # (1, C, M + 1, h, w)
            future_t = 1 + (d.future_frames - 1) // m.temporal_compression
            for view in d.views:
                z = encoded[view]
                pad = torch.zeros((*z.shape[:2], future_t - 1, *z.shape[3:]), device=z.device)
                latents.append(torch.cat([z, pad], dim=2))
            caption, mask = self.captions.get(observation.task)
            state = torch.as_tensor(np.asarray(observation.state, dtype=np.float32))
            batch: dict[str, Any] = {
                "latents": torch.stack(latents, dim=1),  # (1, V, C, T, h, w)
                "cond_mask": torch.arange(memory + future_t, device=self.device)[None] < memory + 1,
                "caption": caption[None].to(self.device),
                "caption_mask": mask[None].to(self.device),
                "state": self.normalizer.normalize("state", state)[None].to(self.device),
            }
            if d.tactile_at_action_head:
                z = encoded["tactile"]  # (1, C, M + 1, h, w) -> tokens (1, (M + 1) h w, C)
                batch["tactile"] = z.flatten(2).transpose(1, 2)
            # without the sampler's noise, the backbone's future-frame noise is one fixed draw as well: the same
            # observation then always gives the same chunk (no chunk-to-chunk jitter from the draws)
            generator = (
                self.generator if self.noise > 0 else torch.Generator(self.device).manual_seed(self.seed)
            )
            out = self.model.predict_chunk(
                batch, steps=self.denoise_steps, generator=generator, noise=self.noise
            )
        action = out["action"][0].float().cpu()
        if "force" not in out:
            force = np.full((action.shape[0], 3), np.nan, dtype=np.float32)  # never predicted: not a value
        elif "force" in self.normalizer.mean:
            force = self.normalizer.denormalize("force", out["force"][0].float().cpu()).numpy()
        else:
            force = out["force"][0].float().cpu().numpy()
        return Chunk(
            action=self.normalizer.denormalize("action", action).numpy(),
            force=force,
            state=self.normalizer.denormalize("state", out["state"][0].float().cpu()).numpy(),
            latency_s=time.perf_counter() - t0,
        )


# ---- the wire format ----------------------------------------------------------------------------------------


def _pack(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return {"__nd__": True, "dtype": value.dtype.str, "shape": list(value.shape), "data": value.tobytes()}
    if isinstance(value, dict):
        return {k: _pack(v) for k, v in value.items()}
    return value


def _unpack(value: Any) -> Any:
    if isinstance(value, dict):
        if value.get("__nd__"):
            dtype = np.dtype(value["dtype"])
            if dtype.hasobject:
                raise ValueError("object arrays are not accepted")  # data, never code
            return np.frombuffer(value["data"], dtype=dtype).reshape(value["shape"]).copy()
        return {k: _unpack(v) for k, v in value.items()}
    return value


def encode_message(payload: dict[str, Any]) -> bytes:
    import msgpack

    return bytes(msgpack.packb(_pack(payload), use_bin_type=True))


def decode_message(data: bytes) -> dict[str, Any]:
    import msgpack

    value = _unpack(msgpack.unpackb(data, raw=False))
    if not isinstance(value, dict):
        raise ValueError("a policy message must be a map")
    return value


TOKEN_ENV = "VTAM_POLICY_TOKEN"  # where `vtam serve-policy` and `vtam eval` look for the token by default


def is_loopback(host: str) -> bool:
    """Whether binding `host` keeps a server on this machine ("" and 0.0.0.0 are every interface)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: whatever interface it resolves to is reachable from elsewhere


class PolicyServer:
    """Serve a `Policy` over a websocket on `host:port` (127.0.0.1 unless told otherwise).

    With `token`, a client that does not send it in the handshake is refused (HTTP 401) before anything is
    served; any host but loopback requires one. A connection from a web page (one with an Origin header) is
    refused (HTTP 403): the policy's clients are programs, and a page the operator has open must not be one.
    """

    def __init__(
        self, policy: Policy, *, host: str = "127.0.0.1", port: int = 8765, token: str | None = None
    ) -> None:
        token = token.strip() if token is not None else None
        if token is not None and not token:
            raise ValueError("the access token is empty; give a real one or none")
        if token is None and not is_loopback(host):
            raise ValueError(
                f"serving the policy on {host} reaches the network: give an access token (--token or "
                f"{TOKEN_ENV}) that its clients send, or bind 127.0.0.1"
            )
        self.policy = policy
        self.host, self.port = host, port
        self._token = token.encode() if token is not None else None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None

    def _check_access(self, connection: Any, request: Any) -> Any:
        """Refuse the handshake of a client without the token: it never reaches `_handle`."""
        from http import HTTPStatus

        if self._token is not None:
            scheme, _, given = str(request.headers.get("Authorization", "")).partition(" ")
            # compare_digest: a wrong token takes as long to refuse however many of its first bytes are right
            if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), self._token):
                return connection.respond(
                    HTTPStatus.UNAUTHORIZED,
                    "this policy server needs its access token (Authorization: Bearer TOKEN); "
                    "none or a wrong one was sent\n",
                )
        return None

    async def _handle(self, websocket: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        with contextlib.suppress(ConnectionClosed):  # a client that goes away is not the server's error
            await self._serve_client(websocket)

    async def _serve_client(self, websocket: Any) -> None:
        async for message in websocket:
            try:
                request = decode_message(message)
                if request.get("describe"):
                    await websocket.send(encode_message({"spec": self.policy.spec.to_dict()}))
                    continue
                observation = Observation(
                    images=request["images"], state=request["state"], task=str(request.get("task", ""))
                )
                chunk = await asyncio.get_running_loop().run_in_executor(
                    None, self.policy.predict, observation
                )
                reply = {
                    "action": chunk.action,
                    "force": chunk.force,
                    "state": chunk.state,
                    "latency_s": chunk.latency_s,
                }
            except Exception as e:  # a bad request gets an error reply; the server keeps serving
                reply = {"error": f"{type(e).__name__}: {e}"}
            await websocket.send(encode_message(reply))

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        self._stop = asyncio.Event()
        async with serve(
            self._handle,
            self.host,
            self.port,
            max_size=64 << 20,
            compression=None,  # deflating raw camera frames costs ~0.8 s a request for little gain
            origins=[None],  # programs send no Origin header; a browser always does
            process_request=self._check_access,
        ) as server:
            self.port = server.sockets[0].getsockname()[1] if self.port == 0 else self.port
            self._ready.set()
            await self._stop.wait()

    def start(self) -> PolicyServer:
        """Serve in a background thread; returns once the socket listens."""
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._loop.run_until_complete, args=(self._serve(),), daemon=True
        )
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError(f"the policy server did not start on {self.host}:{self.port}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=5)


class PolicyAccessDenied(PermissionError, ConnectionError):
    """The policy server refused this client's access token (or its lack of one)."""


class RemotePolicy:
    """The client of a `PolicyServer`: the same `predict` as a local policy. `token`: the server's access token,
    sent in the handshake (a server on loopback without one needs none)."""

    def __init__(self, url: str, *, token: str | None = None, timeout_s: float = 10.0) -> None:
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        headers = {"Authorization": f"Bearer {token.strip()}"} if token else None
        try:
            self._ws = connect(
                url, max_size=64 << 20, open_timeout=timeout_s, additional_headers=headers, compression=None
            )
        except InvalidStatus as e:
            if e.response.status_code == 401:
                given = "the access token given was refused" if token else "it needs an access token"
                raise PolicyAccessDenied(
                    f"the policy server at {url} refused this client: {given}; set the token the server was "
                    f"started with (`vtam eval --policy-token TOKEN` or {TOKEN_ENV})"
                ) from e
            raise ConnectionError(f"the policy server at {url} refused the connection ({e})") from e
        except (OSError, TimeoutError) as e:
            raise ConnectionError(
                f"cannot reach the policy server at {url} ({e}); start it with `vtam serve-policy` there"
            ) from e
        self.timeout_s = timeout_s
        self._ws.send(encode_message({"describe": True}))
        reply = decode_message(self._ws.recv(timeout=timeout_s))  # type: ignore[arg-type]
        if "spec" not in reply:
            raise RuntimeError(
                f"the policy server at {url} did not describe its policy: {reply.get('error')}"
            )
        self._spec = PolicySpec.from_dict(reply["spec"])

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def predict(self, observation: Observation) -> Chunk:
        t0 = time.perf_counter()
        self._ws.send(
            encode_message(
                {
                    "images": observation.images,
                    "state": np.asarray(observation.state),
                    "task": observation.task,
                }
            )
        )
        reply = decode_message(self._ws.recv(timeout=self.timeout_s))  # type: ignore[arg-type]
        if "error" in reply:
            raise RuntimeError(f"the policy server failed: {reply['error']}")
        return Chunk(reply["action"], reply["force"], reply["state"], latency_s=time.perf_counter() - t0)

    def close(self) -> None:
        self._ws.close()
