"""The camera learner's training step, timed (``safe-mpc-benchmark --sections vision_training``).

* ``vision_train_step_ms``: median wall time of one batch of the default recipe (a perception
  member of ``CartPoleVisionConfig``'s learner, its batch size, the faithful loss with the
  dropout regularisers, Adam and the one-cycle schedule) through ``Trainer.run_epoch``, the
  path every fit takes, on one core; ``vision_train_step_per_sample_us`` per frame stack.
* ``vision_train_step_gflops``: the step's counted floating-point work
  (``torch.utils.flop_counter``: convolutions and matrix products, forward and backward) over
  its median time: how close the step is to the core's arithmetic limit (an overhead-bound
  step is far below it).
* ``vision_train_step_channels_last_ms`` / ``..._channels_last_vs_default_ratio``: the same
  step with the network and the frames in ``channels_last`` memory format, interleaved with
  the default one; ``..._channels_last_first_loss_difference``: their first step's loss
  from the same weights and masks (the same arithmetic in another order; the weights then
  drift apart, as Adam's first steps move a weight whose gradient is near zero by the
  learning rate whichever its sign).
* ``vision_train_step_two_threads_ms`` / ``..._two_threads_speedup``: the default step on two
  torch threads (what the job's fits use on this machine's two cores) and its speedup over one
  thread; below 2, two single-threaded fits side by side would do more work per second.
"""

import dataclasses
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from diagrams.experiments.vision.config import CartPoleVisionConfig, PerceptionLearnerConfig
from diagrams.experiments.vision.learners import vgg_config
from systems.learning import DropoutVGG
from systems.learning.training import Trainer

STATE_FEATURES = 5  # the perception's targets: x, xdot, sin theta, cos theta, thetadot


def _trainer(channels_last: bool, steps: int, seed: int = 0) -> tuple[Trainer, tuple]:
    """A trainer of the default perception recipe on one batch of random frame stacks, its
    schedule long enough for ``steps`` batches."""
    config = CartPoleVisionConfig()
    learner = config.learner
    if not isinstance(learner, PerceptionLearnerConfig):
        raise TypeError("the camera job's default learner is the perception learner")
    training = dataclasses.replace(learner.training, max_epochs=steps)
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
    if channels_last:
        network.to(memory_format=torch.channels_last)
        trainer.x_train = trainer.x_train.contiguous(memory_format=torch.channels_last)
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
    """The median step of ``trainer`` on two torch threads (the caller's count restored)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        return float(np.median([_step(trainer, arguments, s)[0] for s in range(1, steps + 1)]))
    finally:
        torch.set_num_threads(threads)


def benchmark_vision_training(steps: int = 20) -> dict:
    """The default recipe's training step, with ``channels_last`` beside it, interleaved, and on
    two threads after them."""
    torch.set_num_threads(1)
    # The default trainer's schedule covers its two-thread steps too.
    default, default_arguments = _trainer(channels_last=False, steps=2 * steps + 2)
    other, other_arguments = _trainer(channels_last=True, steps=steps + 2)
    with FlopCounterMode(display=False) as counter:
        _, first_loss = _step(default, default_arguments, 0)
    _, other_first_loss = _step(other, other_arguments, 0)
    times: dict[str, list[float]] = {"default": [], "channels_last": []}
    for step in range(1, steps + 1):
        times["default"].append(_step(default, default_arguments, step)[0])
        times["channels_last"].append(_step(other, other_arguments, step)[0])
    median = {name: float(np.median(values)) for name, values in times.items()}
    batch = default.x_train.shape[0]
    two_threads = _two_threads_step_seconds(default, default_arguments, steps)
    return {
        "vision_train_step_ms": median["default"] * 1e3,
        "vision_train_step_per_sample_us": median["default"] / batch * 1e6,
        "vision_train_step_batch": int(batch),
        "vision_train_step_gflops": counter.get_total_flops() / median["default"] / 1e9,
        "vision_train_step_channels_last_ms": median["channels_last"] * 1e3,
        "vision_train_step_channels_last_vs_default_ratio": median["channels_last"]
        / median["default"],
        "vision_train_step_channels_last_first_loss_difference": abs(first_loss - other_first_loss),
        "vision_train_step_two_threads_ms": two_threads * 1e3,
        "vision_train_step_two_threads_speedup": median["default"] / two_threads,
    }
