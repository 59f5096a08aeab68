"""Which replies a link may still receive: the ledger behind "a reply answers the request that asked".

Neither a Protocol 2.0 status packet nor a CAN register response carries a transaction id. What they
do carry (serial: the id and the parameter count; CAN: servo id, address and size) is a request's
*signature*. A request whose attempt went unanswered still owes a reply of its signature, which may
arrive during a later request. The links keep this ledger and never wait for a signature still owed:
a read is padded by a few bytes into a free signature (reads have no side effects), anything else
waits behind a fence (a read of a free signature whose answer, the device answering in order, proves
that everything sent before it has arrived or is lost).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Hashable, Iterable

MAX_PAD = 8  # a read may grow by up to this many bytes to get a signature nobody owes


class Ledger:
    """Signature -> number of copies sent and not yet answered."""

    def __init__(self) -> None:
        self._owed: Counter[Hashable] = Counter()

    def owes(self, sig: Hashable) -> bool:
        return self._owed[sig] > 0

    def expect(self, sig: Hashable, copies: int = 1) -> None:
        """`copies` requests of this signature went out and their replies have not come (yet)."""
        if copies > 0:
            self._owed[sig] += copies

    def arrived(self, sig: Hashable) -> None:
        """A reply nobody was waiting for came: one copy fewer is owed."""
        if self._owed[sig] > 0:
            self._owed[sig] -= 1
            if not self._owed[sig]:
                del self._owed[sig]

    def fenced(self, still: Iterable[Hashable] = ()) -> None:
        """A fence was answered: only `still` (fence copies sent after the answered one) may come."""
        self._owed = Counter(still)

    def __len__(self) -> int:
        return sum(self._owed.values())


def padded_read(free, addr: int, size: int, table_size: int) -> tuple[int, int, int] | None:
    """The read (address, size, bytes to skip) nearest to (addr, size) whose reply size `free(size)`
    accepts, staying inside the table; None if none within MAX_PAD bytes is free."""
    for pad in range(MAX_PAD + 1):
        if not free(size + pad):
            continue
        if addr + size + pad <= table_size:
            return addr, size + pad, 0
        if addr - pad >= 0:
            return addr - pad, size + pad, pad
    return None
