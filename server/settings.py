"""Policy server settings: one pydantic-settings model, from arguments or DEICTIC_* variables."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, StringConstraints, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from server.canary import CanaryRule
from shared.api import POLICY_NAME
from shared.learning.configs import RefineConfig

PolicyName = Annotated[str, StringConstraints(pattern=POLICY_NAME)]


class ServerSettings(BaseSettings):
    """Everything ``deictic serve`` can be told; each also reads ``DEICTIC_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="DEICTIC_", extra="forbid")

    checkpoint: Path | None = None
    """Checkpoint the default policy serves at start; without one it waits for PUT /v1/policy."""
    default_policy: PolicyName = "default"
    """Name of the policy ``checkpoint`` seeds, which every request that names none gets."""
    policies: dict[PolicyName, Path] = {}
    """More policies served beside the default: name to start checkpoint (env: JSON)."""
    host: str = "127.0.0.1"
    """Interface to listen on."""
    port: int = Field(8000, ge=0, le=65535)
    """TCP port (0: any free port)."""
    token_file: Path | None = None
    """File holding the management bearer token (first line)."""
    management_token: SecretStr | None = None
    """The management bearer token itself (overrides token_file); none disables management."""
    act_open: bool = True
    """False: /v1/act also needs a bearer token (act_token, or the management token)."""
    act_token: SecretStr | None = None
    """Bearer token robots use for /v1/act when act_open is False."""
    state_key: SecretStr | None = None
    """HMAC key of state tokens; replicas behind one load balancer must share it.
    None: a random per-process key (tokens then only work on this process)."""
    state_token_ttl_s: float = 86400.0
    """Seconds a state token stays valid (<= 0: forever)."""
    max_body_bytes: int = Field(4 * 1024 * 1024, ge=1)
    """Largest request body of /v1/act (and everything but checkpoint uploads)."""
    max_checkpoint_bytes: int = Field(64 * 1024 * 1024, ge=1)
    """Largest checkpoint upload (PUT /v1/policy)."""
    drain_body_bytes: int = Field(256 * 1024 * 1024, ge=0)
    """A body over its limit is read and dropped up to this size before the 413, so the
    client can read the answer; a larger one is cut off (the client may see a reset)."""
    keep_versions: int = Field(3, ge=1)
    """Policy versions kept for rollback, the serving one included."""
    store_dir: Path | None = None
    """Directory that keeps those versions across restarts (made if missing; one server
    each). None: they live in memory, and a restart serves the start checkpoint again."""
    monitor_interval_s: float = Field(1.0, gt=0)
    """Seconds between the monitor thread's checks (event-loop lag, store directory)."""
    torch_threads: int = Field(2, ge=1)
    """torch CPU threads for inference."""
    inference_concurrency: int = Field(1, ge=1)
    """Forward passes run at once (more only helps with spare cores or a GPU)."""
    max_batch: int = Field(2, ge=1)
    """Most concurrent /v1/act requests of one policy scored in one forward pass
    (server.batching). 2 by default: on two CPU cores a dense pass is bound by memory
    traffic, and per state a pass of 2 costs 0.99-1.1x a lone state's, of 4 1.1-1.2x
    and of 8 1.2-1.25x (2026-12-24, heap kept: shared.procfs.keep_freed_memory; 1.5-2.2x
    and 1.6-3.7x at 4 and 8 without, from page faults; docs/notebook/benchmarks.md), so
    pairs cost about nothing and larger batches lose; they pay where a pass's fixed cost
    dominates (a GPU). 1: no batching."""
    decode_concurrency: int = Field(2, ge=1)
    """Request bodies decoded at once in worker threads; more wait (hostile uploads
    cannot take every thread)."""
    refine: str = "off"
    """/v1/act's best answer searched between lattice poses: ``off`` or
    CANDIDATESxOFFSETSxTURNS such as ``3x5x5`` (shared.learning.refine; docs/server.md).
    Off by default: the lattice's best, as trained."""
    canary: bool = True
    """Roll a new version back by itself when the cell's outcome reports show it worse than
    the version it replaced (server.canary; docs/server.md). Off: outcomes are still
    counted and shown, nothing is rolled back."""
    canary_window: int = Field(50, ge=2)
    """The canary's window: a new version is judged over its first this many reported
    outcomes, against the last this many of the version it replaced; having passed them,
    it is never rolled back by the canary."""
    canary_min_episodes: int = Field(10, ge=1)
    """Outcomes the new version, and the one it replaced, need before the canary tests."""
    canary_alpha: float = Field(0.005, gt=0, lt=1)
    """Significance of the canary's one-sided Fisher exact test, at each look. 0.005: a
    version as good as the one before is rolled back within the window with at most 1.3 %
    chance (server.canary.rollback_chance, defaults above)."""
    device: str = "cpu"
    """torch device: cpu, cuda, cuda:N or auto."""
    log_level: str = "info"
    """Log level of the JSON logs."""

    @field_validator("refine")
    @classmethod
    def _refine_spelled(cls, value: str) -> str:
        return RefineConfig.spelled(value)  # ValueError says the form

    def refine_config(self) -> RefineConfig | None:
        """The parsed ``refine``."""
        return RefineConfig.parse(self.refine)

    def canary_rule(self) -> CanaryRule:
        """The canary settings as the rule they make."""
        return CanaryRule(
            self.canary, self.canary_window, self.canary_min_episodes, self.canary_alpha
        )

    @model_validator(mode="after")
    def _canary_window_holds_its_minimum(self) -> ServerSettings:
        if self.canary_min_episodes > self.canary_window:
            raise ValueError(
                f"canary_min_episodes ({self.canary_min_episodes}) exceeds canary_window "
                f"({self.canary_window})"
            )
        return self

    @model_validator(mode="after")
    def _default_named_once(self) -> ServerSettings:
        if self.default_policy in self.policies:
            raise ValueError(
                f"policy {self.default_policy!r} is the default one: give its checkpoint "
                "as checkpoint"
            )
        return self

    def management_secret(self) -> str | None:
        """The management token from the setting or the token file, if any."""
        if self.management_token is not None:
            return self.management_token.get_secret_value() or None
        if self.token_file is not None:
            lines = self.token_file.read_text().splitlines()
            token = lines[0].strip() if lines else ""
            if not token:
                raise ValueError(f"token file {self.token_file} is empty")
            return token
        return None
