"""Joining the other processes of a multi-process run (JAX's multi-controller runtime).

Nothing here schedules work: `jax.distributed.initialize` connects the processes (given
`--coordinator HOST:PORT --num-processes N --process-id I`, or detected from a cluster
launcher such as SLURM with `--cluster`), each caller splits its own work by
`jax.process_index()`, and `barrier` waits for all of them at the coordination service.
"""

import argparse


def add_process_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of a command that can run as one of N processes."""
    m = parser.add_argument_group("processes (jax.distributed; one process per accelerator or host)")
    m.add_argument("--coordinator", default=None, help="HOST:PORT of process 0")
    m.add_argument("--num-processes", type=int, default=None, help="how many processes take part")
    m.add_argument("--process-id", type=int, default=None, help="this process's index, 0 .. N-1")
    m.add_argument("--cluster", action="store_true", help="take the three from the cluster launcher (SLURM, ...)")
    m.add_argument("--timeout", type=int, default=300, help="seconds to wait for the other processes (default 300)")


PROCESS_FLAGS = ("coordinator", "num_processes", "process_id", "cluster", "timeout")


def join(args: argparse.Namespace) -> tuple[int, int]:
    """Connects to the other processes when the flags ask for it; (process index, process
    count), (0, 1) alone. Call it before anything touches a JAX backend."""
    import jax

    from rvggt_jax.errors import UserError

    given = [args.coordinator is not None, args.num_processes is not None, args.process_id is not None]
    if any(given) and not all(given):
        raise UserError("--coordinator, --num-processes and --process-id go together")
    if all(given) or args.cluster:
        kwargs = {}
        if all(given):
            if args.num_processes < 1 or not 0 <= args.process_id < args.num_processes:
                raise UserError(f"--process-id must be in [0, {args.num_processes}), got {args.process_id}")
            kwargs = dict(
                coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id
            )
        try:
            jax.distributed.initialize(**kwargs, initialization_timeout=args.timeout)
        except Exception as e:  # noqa: BLE001 - the runtime's own message, on one line
            raise UserError(f"cannot join the other processes: {str(e).splitlines()[0]}") from None
    return jax.process_index(), jax.process_count()


def barrier(name: str, hours: float = 72.0) -> None:
    """Waits for every process at the coordination service's barrier `name` (no-op alone).

    Shares can take hours, so the wait is long; a process that dies is noticed by the
    service's heartbeats and fails the barrier instead. (A device collective would do,
    but the CPU's gloo gives up after 30 s of waiting.)"""
    import jax

    if jax.process_count() == 1:
        return
    from jax._src import distributed

    distributed.global_state.client.wait_at_barrier(name, int(hours * 3600 * 1000))


def leave() -> None:
    """Disconnects, after a last barrier so that no process exits while another still
    talks to the service (no-op alone)."""
    import jax

    if jax.process_count() == 1:
        return
    barrier("rvggt-leave")
    jax.distributed.shutdown()
