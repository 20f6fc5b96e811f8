"""The camera learner's training step, timed (``safe-mpc-benchmark --sections vision_training``).

* ``vision_train_step_ms``: median wall time of one batch of the default recipe (a perception
  member of ``CartPoleVisionConfig``'s learner, its batch size and memory format, the faithful
  loss with the dropout regularisers, Adam and the one-cycle schedule) through
  ``Trainer.run_epoch``, the path every fit takes, on one core;
  ``vision_train_step_per_sample_us`` per frame stack; ``vision_train_step_memory_format`` the
  recipe's layout.
* ``vision_train_step_gflops``: the step's counted floating-point work
  (``torch.utils.flop_counter``: convolutions and matrix products, forward and backward) over
  its median time: how close the step is to the core's arithmetic limit (an overhead-bound
  step is far below it).
* ``vision_train_step_contiguous_ms`` / ``vision_train_step_channels_last_ms`` and
  ``..._channels_last_vs_contiguous_ratio``: the same step in either memory format
  (``TrainingConfig.memory_format``), interleaved; ``..._channels_last_first_loss_difference``:
  their first step's loss from the same weights and masks (the same arithmetic in another
  order; the weights then drift apart, as Adam's first steps move a weight whose gradient is
  near zero by the learning rate whichever its sign).
* ``vision_train_step_two_threads_ms`` / ``..._two_threads_speedup``: the recipe's step on two
  torch threads and its speedup over one thread; below 2, two single-threaded fits side by
  side do more work per second than one fit on two threads (``training_processes``).
"""

import dataclasses
import os
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from diagrams.experiments.vision.config import CartPoleVisionConfig, PerceptionLearnerConfig
from diagrams.experiments.vision.learners import vgg_config
from systems.learning import DropoutVGG
from systems.learning.training import Trainer

STATE_FEATURES = 5  # the perception's targets: x, xdot, sin theta, cos theta, thetadot


def _trainer(memory_format: str, steps: int, seed: int = 0) -> tuple[Trainer, tuple]:
    """A trainer of the default perception recipe in ``memory_format`` on one batch of random
    frame stacks, its schedule long enough for ``steps`` batches."""
    config = CartPoleVisionConfig()
    learner = config.learner
    if not isinstance(learner, PerceptionLearnerConfig):
        raise TypeError("the camera job's default learner is the perception learner")
    training = dataclasses.replace(learner.training, max_epochs=steps, memory_format=memory_format)
    batch = training.batch_size
    shape = config.camera.observation_shape
    rng = np.random.default_rng(seed)
    frames = rng.random((batch + 1, *shape), dtype=np.float32)
    states = rng.normal(size=(batch + 1, STATE_FEATURES))
    torch.manual_seed(seed)
    network = DropoutVGG(
        vgg_config(
            config,
            learner.network,
            output_dim=STATE_FEATURES,
            weight_regularizer=1e-6,
            dropout_regularizer=1e-5,
        )
    )
    scaling = (np.zeros(shape), np.ones(shape), np.zeros(STATE_FEATURES), np.ones(STATE_FEATURES))
    trainer = Trainer(network, scaling, training, seed)
    trainer.set_data(frames, states, np.arange(batch), np.array([batch]))
    network.train()
    optimizer, scheduler = trainer.make_optimizer()
    return trainer, (torch.arange(batch), optimizer, scheduler)


def _step(trainer: Trainer, arguments: tuple, step: int) -> tuple[float, float]:
    """One step, its dropout masks drawn from seed ``step`` (both layouts draw the same):
    ``(seconds, loss)``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(step)
        began = time.perf_counter()
        loss, _ = trainer.run_epoch(*arguments)
        return time.perf_counter() - began, loss


def _two_threads_step_seconds(trainer: Trainer, arguments: tuple, steps: int) -> float:
    """The median step of ``trainer`` on two torch threads, the process allowed two cores for
    it (``safe-mpc-benchmark`` pins itself to one; the caller's threads and cores restored)."""
    threads = torch.get_num_threads()
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_setaffinity") else None
    if cores is not None and len(cores) < 2 and (os.cpu_count() or 1) >= 2:
        try:
            os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
        except OSError:  # the machine does not let this process have them
            pass
    torch.set_num_threads(2)
    try:
        return float(np.median([_step(trainer, arguments, s)[0] for s in range(1, steps + 1)]))
    finally:
        torch.set_num_threads(threads)
        if cores is not None:
            os.sched_setaffinity(0, cores)


def benchmark_vision_training(steps: int = 20) -> dict:
    """The default recipe's training step in both memory formats, interleaved, then the
    recipe's on two threads."""
    torch.set_num_threads(1)
    recipe = CartPoleVisionConfig().learner.training.memory_format
    formats = ("contiguous", "channels_last")
    # The recipe's trainer's schedule covers its two-thread steps too.
    trainers = {f: _trainer(f, 2 * steps + 2 if f == recipe else steps + 2) for f in formats}
    first_loss = {}
    with FlopCounterMode(display=False) as counter:
        _, first_loss[recipe] = _step(*trainers[recipe], 0)
    other = next(f for f in formats if f != recipe)
    _, first_loss[other] = _step(*trainers[other], 0)
    times: dict[str, list[float]] = {f: [] for f in formats}
    for step in range(1, steps + 1):
        for memory_format in formats:
            times[memory_format].append(_step(*trainers[memory_format], step)[0])
    median = {name: float(np.median(values)) for name, values in times.items()}
    batch = trainers[recipe][0].x_train.shape[0]
    two_threads = _two_threads_step_seconds(*trainers[recipe], steps)
    return {
        "vision_train_step_ms": median[recipe] * 1e3,
        "vision_train_step_memory_format": recipe,
        "vision_train_step_per_sample_us": median[recipe] / batch * 1e6,
        "vision_train_step_batch": int(batch),
        "vision_train_step_gflops": counter.get_total_flops() / median[recipe] / 1e9,
        "vision_train_step_contiguous_ms": median["contiguous"] * 1e3,
        "vision_train_step_channels_last_ms": median["channels_last"] * 1e3,
        "vision_train_step_channels_last_vs_contiguous_ratio": median["channels_last"]
        / median["contiguous"],
        "vision_train_step_channels_last_first_loss_difference": abs(
            first_loss["contiguous"] - first_loss["channels_last"]
        ),
        "vision_train_step_two_threads_ms": two_threads * 1e3,
        "vision_train_step_two_threads_speedup": median[recipe] / two_threads,
    }
