"""rcl's wait, take and publish of serialized messages called through ctypes: the ping-pong's
hot path without rclpy's binding (``bench pingpong``'s case *Python, ctypes against rcl*), to
tell the binding's share of a hop from the interpreter's and the middleware's."""

from __future__ import annotations

import ctypes as C
import os


def _lib(name: str):
    """The library ``name`` (e.g. librcl) that rclpy has loaded into this process."""
    import rclpy  # noqa: F401  (loads librcl and librcutils)

    with open("/proc/self/maps") as f:
        for line in f:
            path = line.split()[-1]
            if os.path.basename(path).startswith(name + ".so"):
                return C.CDLL(path)
    return C.CDLL(name + ".so")


class Allocator(C.Structure):  # rcutils_allocator_t
    _fields_ = [(k, C.c_void_p) for k in ("allocate", "deallocate", "reallocate", "zero", "state")]


class WaitSet(C.Structure):  # rcl_wait_set_t: six (array, size) pairs and impl
    _fields_ = (
        [("subscriptions", C.POINTER(C.c_void_p)), ("n_subscriptions", C.c_size_t)]
        + [
            (f"{k}{i}", t)
            for i in range(5)
            for k, t in (("array", C.c_void_p), ("size", C.c_size_t))
        ]
        + [("impl", C.c_void_p)]
    )


class Bytes(C.Structure):  # rcutils_uint8_array_t (rcl_serialized_message_t)
    _fields_ = [
        ("buffer", C.POINTER(C.c_uint8)),
        ("buffer_length", C.c_size_t),
        ("buffer_capacity", C.c_size_t),
        ("allocator", Allocator),
    ]


def _bind():
    rcl, rcu = _lib("librcl"), _lib("librcutils")
    rcu.rcutils_get_default_allocator.restype = Allocator
    rcl.rcl_get_zero_initialized_wait_set.restype = WaitSet
    rcl.rcl_wait_set_init.argtypes = (
        [C.POINTER(WaitSet)]
        + [C.c_size_t] * 6
        + [
            C.c_void_p,
            Allocator,
        ]
    )
    rcl.rcl_wait_set_clear.argtypes = [C.POINTER(WaitSet)]
    rcl.rcl_wait_set_add_subscription.argtypes = [C.POINTER(WaitSet), C.c_void_p, C.c_void_p]
    rcl.rcl_wait.argtypes = [C.POINTER(WaitSet), C.c_int64]
    rcl.rcl_take_serialized_message.argtypes = [
        C.c_void_p,
        C.POINTER(Bytes),
        C.c_void_p,
        C.c_void_p,
    ]
    rcl.rcl_publish_serialized_message.argtypes = [C.c_void_p, C.POINTER(Bytes), C.c_void_p]
    rcu.rcutils_uint8_array_init.argtypes = [C.POINTER(Bytes), C.c_size_t, C.POINTER(Allocator)]
    return rcl, rcu


class Waiter:
    """A wait set over rclpy subscriptions, and their serialized takes, through rcl directly."""

    def __init__(self, context, subscriptions):
        self.rcl, rcu = _bind()
        self.alloc = rcu.rcutils_get_default_allocator()
        self.ws = self.rcl.rcl_get_zero_initialized_wait_set()
        self.ptrs = [s.handle.pointer for s in subscriptions]
        ret = self.rcl.rcl_wait_set_init(
            C.byref(self.ws), len(self.ptrs), 0, 0, 0, 0, 0, context.handle.pointer, self.alloc
        )
        if ret != 0:
            raise RuntimeError(f"rcl_wait_set_init: {ret}")
        self.msg = Bytes()
        if rcu.rcutils_uint8_array_init(C.byref(self.msg), 256, C.byref(self.alloc)) != 0:
            raise RuntimeError("rcutils_uint8_array_init failed")
        self.info = C.create_string_buffer(256)  # rmw_message_info_t (~60 bytes)

    def wait(self, timeout_ns: int) -> list[int]:
        """The indices of the subscriptions with messages, after up to ``timeout_ns``."""
        ws = C.byref(self.ws)
        self.rcl.rcl_wait_set_clear(ws)
        for p in self.ptrs:
            self.rcl.rcl_wait_set_add_subscription(ws, p, None)
        if self.rcl.rcl_wait(ws, timeout_ns) != 0:
            return []
        ready = self.ws.subscriptions
        return [i for i in range(len(self.ptrs)) if ready[i]]

    def take(self, i: int) -> bytes | None:
        """The next serialized message of subscription ``i``, or None."""
        if self.rcl.rcl_take_serialized_message(self.ptrs[i], C.byref(self.msg), self.info, None):
            return None
        return C.string_at(self.msg.buffer, self.msg.buffer_length)


class Publisher:
    """Serialized publishes of an rclpy publisher through rcl directly."""

    def __init__(self, pub):
        self.rcl, rcu = _bind()
        self.ptr = pub.handle.pointer
        self.buf = (C.c_uint8 * 256)()
        self.msg = Bytes(C.cast(self.buf, C.POINTER(C.c_uint8)), 0, 256)
        self.msg.allocator = rcu.rcutils_get_default_allocator()

    def publish(self, data: bytes) -> None:
        C.memmove(self.buf, data, len(data))
        self.msg.buffer_length = len(data)
        ret = self.rcl.rcl_publish_serialized_message(self.ptr, C.byref(self.msg), None)
        if ret != 0:
            raise RuntimeError(f"rcl_publish_serialized_message: {ret}")
