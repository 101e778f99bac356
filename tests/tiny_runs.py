"""The flags of a train.py run small enough for a test: 4 envs, iterations of 64 env steps (16 vector
steps) with 4 updates each once the 256-step warm-up is over, 16 x 16 networks, 200-step episodes."""

TINY = (
    "--num-envs", "4", "--steps-per-iteration", "16", "--updates-per-step", "0.25", "--buffer-size", "2048",
    "--warmup-steps", "256", "--batch-size", "32", "--hidden-sizes", "16", "16", "--max-episode-steps", "200",
)  # fmt: skip


def tiny_flags(total_steps: int, *more: str) -> list[str]:
    """TINY to ``total_steps`` env steps, then ``more`` (later flags win)."""
    return [*TINY, "--total-steps", str(total_steps), *more]
