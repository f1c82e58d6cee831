"""Processes and the TCP sockets they listen on, read from Linux's /proc: for the tests that stop what they started
and check that nothing listens beyond loopback."""

from pathlib import Path


def processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line) of every process we can read."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        ppid = int(stat[stat.rindex(")") + 2:].split()[1])
        out[int(entry.name)] = (ppid, cmdline)
    return out


def listening(pid: int) -> list[str]:
    """``address:port`` of every TCP socket process ``pid`` listens on (Linux's /proc; IPv6 addresses in hex)."""
    import os

    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table, width in (("tcp", 8), ("tcp6", 32)):
        with open(f"/proc/{pid}/net/{table}") as handle:
            for row in handle.read().splitlines()[1:]:
                fields = row.split()
                local, state, inode = fields[1], fields[3], fields[9]
                if state == "0A" and inode in inodes:  # 0A: LISTEN
                    address, port = local.split(":")
                    if width == 8:
                        address = ".".join(str(int(address[i:i + 2], 16)) for i in (6, 4, 2, 0))
                    out.append(f"{address}:{int(port, 16)}")
    return out


def loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0]
    return host.startswith("127.") or host == "0000000000000000FFFFFFFF0100007F" or host == "00000000000000000000000001000000"
