"""n-step replay that stores each frame once, fed by one or more UAV streams.

Layout: a ring of ``capacity`` slots. A slot holds one frame and, when an action was taken from that frame,
the action, the reward that followed and whether that step ended the episode. A transition's next frame is
not copied: it is the slot that the same stream wrote next, found through ``next_serial``. Every frame ever
written has a serial number (0, 1, 2, ...) and lives in slot ``serial % capacity``; a frame's successor has
a larger serial, so the ring always overwrites a chain from its start and a surviving slot's window is
intact. Several streams (the shared-policy learner's UAVs) write into one ring; their chains interleave in
the slots but never link to each other, and a stream's chain is cut at every episode start.

At an episode's end: a terminated step gets no successor (the return does not bootstrap); a truncated step
links to one extra slot holding the real last frame, with no action, which is only ever a bootstrap frame.
A step flagged both terminated and truncated counts as terminated. A chain can also be cut (``cut``): the
latest action's outcome was lost (a gap in the world's steps, an agent that rejoined), so that action is
forgotten and its frame becomes the bootstrap frame of the step before, as at a truncation.

Each slot also keeps the move made before its frame (``befores``: the action of the slot its stream wrote just
before, as the world applied it; ``LAST_NONE`` at a chain's first frame), the input of a network that also takes
its UAV's last move (``training.networks``), and its ``origin``: (world stream, episode, step) of the
observation it holds, where the caller gives one (-1 otherwise), so a replay can be checked against a recording
of the run.

Frames are kept by a frame store (``store``): ``"lz4"`` (the default) keeps each frame compressed on its own
with LZ4 when it is written, and decompresses only the frames a batch draws, when the batch's frames are
first read (on a pipelined learner's update thread, off the acting path); ``"raw"`` keeps them as they are in
one array. Both give the same bytes back, so the same draws give the same batches. A rendered city frame
takes about 1,500 bytes compressed (``swarm bench learner`` measures it), against 21,168 raw; a frame that
LZ4 does not make smaller is kept uncompressed.

So memory per transition is one frame (compressed or not) plus 47 bytes of bookkeeping (and, compressed,
about 41 bytes of Python object per frame), and one more frame per truncated episode.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import lz4.block
import numpy as np

from training.networks import LAST_NONE

# Slot flags.
HAS_ACTION = 1  # an action was taken from this frame
COMPLETE = 2  # the reward and episode flags of that action are known
TERMINATED = 4  # the step ended the episode: no bootstrap
TRUNCATED = 8  # the step was cut by a time limit: bootstrap from the successor (the real last frame)

NO_SERIAL = -1


class Batch:
    """Sampled n-step transitions: target = returns + discounts * value(next_frames).

    ``frames`` and ``next_frames`` may be given as arrays or as functions that make them; a function is
    called when the frames are first read (a compressed store's sample is decompressed there), once.
    """

    def __init__(
        self,
        frames: np.ndarray | Callable[[], np.ndarray],
        actions: np.ndarray,
        returns: np.ndarray,
        discounts: np.ndarray,
        next_frames: np.ndarray | Callable[[], np.ndarray],
        lasts: np.ndarray | None = None,
        next_lasts: np.ndarray | None = None,
    ) -> None:
        self._frames = frames
        self.actions = actions
        """int64 (B,)."""
        self.returns = returns
        """float32 (B,): sum of gamma^k r_{t+k+1} over the k steps before bootstrapping or termination."""
        self.discounts = discounts
        """float32 (B,): gamma^k where the target bootstraps after k steps, 0 where the episode terminated."""
        self._next_frames = next_frames
        self.lasts = lasts
        """int64 (B,): the move made before each of ``frames`` (``LAST_NONE``: none), where the replay keeps it."""
        self.next_lasts = next_lasts
        """int64 (B,): the move made before each of ``next_frames``."""

    @property
    def frames(self) -> np.ndarray:
        """uint8 (B, *frame shape): the frame each action was taken from."""
        if not isinstance(self._frames, np.ndarray):
            self._frames = self._frames()
        return self._frames

    @property
    def next_frames(self) -> np.ndarray:
        """uint8 (B, *frame shape): the bootstrap frame (any frame where the discount is 0)."""
        if not isinstance(self._next_frames, np.ndarray):
            self._next_frames = self._next_frames()
        return self._next_frames


class RawFrames:
    """A frame store that keeps ``capacity`` frames as they are, in one uint8 array."""

    kind = "raw"

    def __init__(self, capacity: int, frame_shape: tuple[int, ...]) -> None:
        self.frame_shape = tuple(frame_shape)
        self.array = np.zeros((capacity, *frame_shape), dtype=np.uint8)

    def __len__(self) -> int:
        return self.array.shape[0]

    @property
    def nbytes(self) -> int:
        return self.array.nbytes

    def put(self, slot: int, frame: np.ndarray) -> None:
        self.array[slot] = frame

    def __getitem__(self, slots) -> np.ndarray:
        """A copy of the frames in ``slots`` (an int or an array of slots; a slot never written is zeros)."""
        return np.array(self.array[slots])

    def take(self, slots: np.ndarray) -> np.ndarray:
        """The frames of ``slots`` for a batch: copied now."""
        return self.array[slots]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        """Every slot's frame (a copy), e.g. for ``np.array_equal`` of two stores."""
        return self.array.astype(dtype or np.uint8, copy=True)


class Lz4Frames:
    """A frame store that keeps each frame LZ4-compressed, as its own bytes object, one per slot.

    A frame is compressed when it is put (about 10 us for 21 KB) and decompressed when it is read (about 3
    us). Before compressing, each frame is XORed with a fixed 48-byte key (``KEY``), repeated: a flat area
    (one colour, 3 bytes a pixel) then repeats every 48 bytes rather than every 3, and LZ4 decodes long
    matches at an offset of 16 bytes or more about twice as fast as at 3; reading XORs the batch back, 8
    bytes at a time. Frames LZ4 does not make smaller are kept uncompressed (a blob of exactly the
    frame's size is the XORed frame). A batch keeps the blobs it drew, which are immutable, so
    decompressing them later gives the frames as they were when drawn, even if the ring has overwritten
    the slots since.
    """

    kind = "lz4"

    KEY = np.random.default_rng(48).integers(0, 256, 48, dtype=np.uint8)
    """The XOR key; blobs live in memory only (checkpoints hold frames), so it may change between versions."""

    def __init__(self, capacity: int, frame_shape: tuple[int, ...]) -> None:
        self.frame_shape = tuple(frame_shape)
        self.frame_bytes = math.prod(self.frame_shape)
        self.blobs: list[bytes | None] = [None] * capacity
        self.payload = 0
        """Bytes of the blobs held now."""
        self.stored = 0
        """Slots holding a blob."""
        key = np.resize(self.KEY, self.frame_bytes)
        self._key = key.view(np.uint64) if self.frame_bytes % 8 == 0 else key
        """The key over one frame, as words where the frame is a whole number of them."""
        self._empty = key.tobytes()
        """The blob of a slot never written: zeros, XORed."""

    def __len__(self) -> int:
        return len(self.blobs)

    @property
    def nbytes(self) -> int:
        """The blobs' bytes, their bytes-object headers and the list's slot pointers (not malloc's own overhead)."""
        return self.payload + self.stored * _BYTES_HEADER + len(self.blobs) * 8

    def put(self, slot: int, frame: np.ndarray) -> None:
        data = np.ascontiguousarray(frame).reshape(-1).view(self._key.dtype) ^ self._key
        blob = lz4.block.compress(data, store_size=False)
        if len(blob) >= self.frame_bytes:
            blob = data.tobytes()
        old = self.blobs[slot]
        if old is None:
            self.stored += 1
        else:
            self.payload -= len(old)
        self.payload += len(blob)
        self.blobs[slot] = blob

    def __getitem__(self, slots) -> np.ndarray:
        """A copy of the frames in ``slots`` (an int or an array of slots; a slot never written is zeros)."""
        if np.ndim(slots) == 0:
            return self.decode([self.blobs[int(slots)]])[0]
        return self.decode([self.blobs[s] for s in np.asarray(slots).tolist()])

    def take(self, slots: np.ndarray) -> Callable[[], np.ndarray]:
        """The frames of ``slots`` for a batch: their blobs now, decompressed when called."""
        blobs = [self.blobs[s] for s in slots.tolist()]
        return lambda: self.decode(blobs)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        """Every slot's frame, decompressed (a copy), e.g. for ``np.array_equal`` of two stores."""
        return self.decode(self.blobs).astype(dtype or np.uint8, copy=False)

    def decode(self, blobs: Sequence[bytes | None]) -> np.ndarray:
        """The frames of ``blobs`` (None: a slot never written, zeros), in one new array."""
        size, empty = self.frame_bytes, self._empty
        decompress = lz4.block.decompress
        # One join of the decompressed frames is faster than copying them into an array row by row.
        buffer = bytearray().join(
            [empty if b is None else b if len(b) == size else decompress(b, uncompressed_size=size) for b in blobs]
        )
        words = np.frombuffer(buffer, dtype=self._key.dtype).reshape(len(blobs), -1)
        np.bitwise_xor(words, self._key, out=words)
        return words.view(np.uint8).reshape(len(blobs), *self.frame_shape)


_BYTES_HEADER = 33
"""sys.getsizeof(b"") on CPython 64-bit: the header of a bytes object."""

FRAME_STORES = {"raw": RawFrames, "lz4": Lz4Frames}


class ReplayBuffer:
    """A ring of frames with n-step sampling; see the module docstring for the layout."""

    def __init__(
        self,
        capacity: int,
        *,
        gamma: float,
        n_step: int,
        num_streams: int = 1,
        frame_shape: tuple[int, ...] = (84, 84, 3),
        store: str = "lz4",
    ) -> None:
        if capacity < 2 or n_step < 1 or num_streams < 1:
            raise ValueError(f"bad replay shape: capacity {capacity}, n_step {n_step}, streams {num_streams}")
        if store not in FRAME_STORES:
            raise ValueError(f"store = {store!r} is not known: allowed {', '.join(FRAME_STORES)}")
        self.capacity = capacity
        self.gamma = float(gamma)
        self.n_step = n_step
        self.num_streams = num_streams
        self.frame_shape = tuple(frame_shape)
        self.frames: RawFrames | Lz4Frames = FRAME_STORES[store](capacity, self.frame_shape)
        """The frame store: ``frames[slots]`` is a copy of those slots' frames."""
        self.actions = np.zeros(capacity, dtype=np.uint8)
        self.befores = np.full(capacity, LAST_NONE, dtype=np.uint8)
        """Per slot: the move made before its frame (the action of its stream's previous slot), or ``LAST_NONE``."""
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.flags = np.zeros(capacity, dtype=np.uint8)
        self.serials = np.full(capacity, NO_SERIAL, dtype=np.int64)
        self.next_serials = np.full(capacity, NO_SERIAL, dtype=np.int64)
        self.origins = np.full((capacity, 3), -1, dtype=np.int64)
        """Per slot: (world stream, episode, step) of its frame, or -1s where the writer gave none."""
        self.write_count = 0
        """Frames written so far; the next frame gets this serial."""
        self.last_serial = [NO_SERIAL] * num_streams
        """Per stream: the serial of its latest frame in the current episode, or NO_SERIAL."""

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffer's arrays and its frame store."""
        arrays = (self.actions, self.befores, self.rewards, self.flags, self.serials, self.next_serials, self.origins)
        return self.frames.nbytes + sum(a.nbytes for a in arrays)

    def __len__(self) -> int:
        """Frames currently stored."""
        return min(self.write_count, self.capacity)

    def begin_episode(self, stream: int) -> None:
        """Cut ``stream``'s chain: its next frame starts an episode. An action left without outcome is dropped."""
        self.last_serial[stream] = NO_SERIAL

    def add(self, stream: int, frame: np.ndarray, action: int, origin: tuple[int, int, int] | None = None) -> None:
        """Store ``frame`` as ``stream``'s next frame, with the ``action`` taken from it."""
        slot = self._write(stream, frame)
        self.actions[slot] = action
        self.flags[slot] = HAS_ACTION
        if origin is not None:
            self.origins[slot] = origin

    def add_final_frame(self, stream: int, frame: np.ndarray) -> None:
        """Store the last frame of a truncated episode: a bootstrap frame only, and the chain ends there."""
        self._write(stream, frame)
        self.last_serial[stream] = NO_SERIAL

    def record_outcome(
        self, stream: int, reward: float, terminated: bool, truncated: bool, applied: int | None = None
    ) -> None:
        """Complete ``stream``'s latest transition with the reward and episode flags that followed it.

        ``applied`` is the action the world actually applied, when known: it replaces the one stored (the
        world hovers a UAV whose action came too late). Terminated wins over truncated: no bootstrap.
        """
        serial = self.last_serial[stream]
        if serial == NO_SERIAL:
            raise ValueError(f"stream {stream} has no action waiting for an outcome")
        truncated = truncated and not terminated
        slot = serial % self.capacity
        if self.serials[slot] == serial:
            if applied is not None:
                self.actions[slot] = applied
            self.rewards[slot] = reward
            self.flags[slot] |= COMPLETE | (TERMINATED if terminated else 0) | (TRUNCATED if truncated else 0)
        if terminated:
            self.last_serial[stream] = NO_SERIAL

    def before(self, stream: int) -> int:
        """The move made before the frame ``stream`` writes next: the action of its latest frame (as the world
        applied it, once its outcome is in), or ``LAST_NONE`` where its chain starts there."""
        serial = self.last_serial[stream]
        if serial == NO_SERIAL:
            return LAST_NONE
        slot = serial % self.capacity
        if self.serials[slot] != serial or not self.flags[slot] & HAS_ACTION:
            return LAST_NONE
        return int(self.actions[slot])

    def pending(self, stream: int) -> tuple[tuple[int, int, int], int] | None:
        """(origin, action) of ``stream``'s latest frame when an action was taken from it and awaits its outcome."""
        serial = self.last_serial[stream]
        if serial == NO_SERIAL:
            return None
        slot = serial % self.capacity
        if self.serials[slot] != serial or self.flags[slot] & (HAS_ACTION | COMPLETE) != HAS_ACTION:
            return None
        origin = self.origins[slot]
        return (int(origin[0]), int(origin[1]), int(origin[2])), int(self.actions[slot])

    def cut(self, stream: int) -> None:
        """End ``stream``'s chain at its latest frame: the action taken there lost its outcome.

        That action is forgotten (the slot keeps its frame, no action), and the step before it, if complete
        and still stored, bootstraps from that frame as a truncated step does. Nothing is made up: every
        stored reward is one the world gave.
        """
        serial = self.last_serial[stream]
        if serial != NO_SERIAL:
            slot = serial % self.capacity
            if self.serials[slot] == serial and self.flags[slot] & HAS_ACTION and not self.flags[slot] & COMPLETE:
                self.flags[slot] = 0
                # The step before, found by its link (a cut is rare: one scan of the ring).
                for before in np.flatnonzero(self.next_serials == serial):
                    if self.flags[before] & COMPLETE and not self.flags[before] & TERMINATED:
                        self.flags[before] |= TRUNCATED
        self.last_serial[stream] = NO_SERIAL

    def _write(self, stream: int, frame: np.ndarray) -> int:
        if frame.shape != self.frame_shape or frame.dtype != np.uint8:
            raise ValueError(f"expected a uint8 frame of shape {self.frame_shape}, got {frame.dtype} {frame.shape}")
        before = self.before(stream)
        serial = self.write_count
        slot = serial % self.capacity
        self.frames.put(slot, frame)
        self.befores[slot] = before
        self.flags[slot] = 0
        self.rewards[slot] = 0.0
        self.serials[slot] = serial
        self.next_serials[slot] = NO_SERIAL
        self.origins[slot] = -1
        previous = self.last_serial[stream]
        # The predecessor may be gone only in a ring smaller than one episode.
        if previous != NO_SERIAL and self.serials[previous % self.capacity] == previous:
            self.next_serials[previous % self.capacity] = serial
        self.last_serial[stream] = serial
        self.write_count += 1
        return slot

    def n_step_targets(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For transitions starting at ``slots``: (valid, returns, discounts, bootstrap slots).

        Walks each chain up to ``n_step`` steps, all rows at once. A row is invalid if its start holds no
        action or its window reaches a step whose outcome, or a frame, is not stored yet.
        """
        cap = self.capacity
        rows = slots.shape[0]
        valid = (self.flags[slots] & HAS_ACTION) != 0
        active = valid.copy()
        current = slots.copy()
        returns = np.zeros(rows, dtype=np.float64)
        discounts = np.zeros(rows, dtype=np.float64)
        bootstrap = slots.copy()
        power = 1.0
        for step in range(self.n_step):
            flags = self.flags[current]
            valid &= ~active | ((flags & COMPLETE) != 0)
            active &= valid
            returns += np.where(active, power * self.rewards[current], 0.0)
            power *= self.gamma
            successor = self.next_serials[current]
            terminated = active & ((flags & TERMINATED) != 0)
            truncated = active & ((flags & TRUNCATED) != 0) & ~terminated
            # A truncated step bootstraps from the real last frame, one step on.
            discounts = np.where(truncated, power, discounts)
            bootstrap = np.where(truncated, successor % cap, bootstrap)
            active &= ~(terminated | truncated)
            # A continuing step needs its successor frame stored.
            valid &= ~active | (successor != NO_SERIAL)
            active &= valid
            current = np.where(active, successor % cap, current)
            if step == self.n_step - 1:
                discounts = np.where(active, power, discounts)
                bootstrap = np.where(active, current, bootstrap)
        return valid, returns.astype(np.float32), discounts.astype(np.float32), bootstrap

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """``batch_size`` transitions drawn uniformly (with replacement) from the valid ones."""
        size = len(self)
        slots = rng.integers(0, size, batch_size)
        valid, returns, discounts, bootstrap = self.n_step_targets(slots)
        # Invalid draws (a chain's newest steps, final frames) are few: redraw just those rows.
        for _ in range(1000):
            bad = np.flatnonzero(~valid)
            if bad.size == 0:
                break
            slots[bad] = rng.integers(0, size, bad.size)
            v, r, d, b = self.n_step_targets(slots[bad])
            valid[bad], returns[bad], discounts[bad], bootstrap[bad] = v, r, d, b
        else:
            raise ValueError("replay holds no complete transition to sample")
        return Batch(
            frames=self.frames.take(slots),
            actions=self.actions[slots].astype(np.int64),
            returns=returns,
            discounts=discounts,
            next_frames=self.frames.take(bootstrap),
            lasts=self.befores[slots].astype(np.int64),
            next_lasts=self.befores[bootstrap].astype(np.int64),
        )

    def can_sample(self) -> bool:
        """Whether at least one complete transition is stored."""
        if self.write_count == 0:
            return False
        return bool(self.n_step_targets(np.arange(len(self)))[0].any())

    def state_dict(self) -> dict[str, np.ndarray | int | list[int]]:
        """Everything but the frames (saved apart, see ``frames_in``); about 23 bytes per slot."""
        return {
            "capacity": self.capacity,
            "n_step": self.n_step,
            "num_streams": self.num_streams,
            "write_count": self.write_count,
            "last_serial": list(self.last_serial),
            "actions": self.actions.copy(),
            "befores": self.befores.copy(),
            "rewards": self.rewards.copy(),
            "flags": self.flags.copy(),
            "serials": self.serials.copy(),
            "next_serials": self.next_serials.copy(),
            "origins": self.origins.copy(),
        }

    def load_state_dict(self, state: dict) -> None:
        for key in ("capacity", "n_step", "num_streams"):
            if int(state[key]) != getattr(self, key):
                raise ValueError(f"replay {key} is {state[key]} in the checkpoint, {getattr(self, key)} here")
        self.write_count = int(state["write_count"])
        self.last_serial = [int(s) for s in state["last_serial"]]
        for key in ("actions", "rewards", "flags", "serials", "next_serials"):
            getattr(self, key)[...] = np.asarray(state[key])
        # Checkpoints written before origins (or the moves before each frame) were kept have none.
        self.origins[...] = np.asarray(state["origins"]) if "origins" in state else -1
        self.befores[...] = np.asarray(state["befores"]) if "befores" in state else LAST_NONE

    def live_serials(self) -> tuple[int, int]:
        """The serial range [first, end) of the frames stored now."""
        return max(0, self.write_count - self.capacity), self.write_count

    def frames_in(self, first: int, end: int) -> np.ndarray:
        """A copy of the frames with serials in [first, end), in serial order; all must still be stored."""
        low, high = self.live_serials()
        if not low <= first <= end <= high:
            raise ValueError(f"frames {first}..{end} are not all stored (stored: {low}..{high})")
        return self.frames[np.arange(first, end) % self.capacity]

    def put_frames(self, first: int, frames: np.ndarray) -> None:
        """Restore frames with serials from ``first``, skipping those the ring no longer holds."""
        low, high = self.live_serials()
        serials = np.arange(first, first + frames.shape[0])
        for row in np.flatnonzero((serials >= low) & (serials < high)):
            self.frames.put(int(serials[row] % self.capacity), frames[row])
