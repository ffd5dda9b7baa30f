"""The environment process of batched evaluation (``robomutual.eval.batched``), in a module that imports no torch.

A spawned process imports the module of its target function; torch takes seconds of CPU to import, which N
environment processes would pay N times for nothing (they only step simulators).
"""

from __future__ import annotations

from robomutual.eval.rollout import EpisodeRunner, WorkerSettings


def env_process(conn, settings: WorkerSettings, state_dim: int) -> None:
    """One environment process: ("start", job) -> first observation; ("step", action, render_next) -> the next
    observation (None where it will not be read) or, at the episode's end, its result; ("close",) -> exit."""
    from robomutual.envs.factory import make_env
    from robomutual.eval import rollout

    envs: dict[str, object] = {}
    job = runner = frames = None
    lazy = False
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "close":
                return
            if msg[0] == "start":
                job = msg[1]
                if job.task not in envs:
                    envs[job.task] = make_env(job.suite, job.task, settings.image_size, settings.max_steps, state_dim)
                env = envs[job.task]
                probe = rollout._probe_for(job, env)
                revokes = probe is not None and job.prompt.source_task in rollout._implied_by(job)
                frames = [] if job.record_video else None
                record = None if frames is None else (lambda obs, into=frames: into.append(obs["agentview"]))
                runner = EpisodeRunner(env, probe, settings.early_stop, record, revokes)
                lazy = frames is None and getattr(env, "render_images", False)
                obs, _ = runner.start(job.seed, job.episode)
                conn.send(("obs", obs))
                continue
            _, action, render_next = msg
            obs, _ = runner.step(action, render_next if lazy else None)
            if runner.done:
                if lazy:
                    runner.env.render_images = True
                conn.send(("done", rollout.episode_result(job, runner.outcome, settings.early_stop, frames)))
            else:
                conn.send(("obs", obs if render_next or not lazy else None))
    finally:
        for env in envs.values():
            env.close()
        for probe in rollout._state.get("probes", {}).values():
            probe.close()
