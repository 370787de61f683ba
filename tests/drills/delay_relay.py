#!/usr/bin/env python3
"""A TCP relay that delays every chunk, each direction on its own, by a
uniformly drawn DELAY ± JITTER milliseconds, keeping each direction's
order: what `tc netem delay` does to the packets of a link, for kernels
without the netem qdisc (netns-partition.sh uses it only there).

Usage: delay_relay.py LISTEN_PORT TARGET_PORT DELAY_MS JITTER_MS
Listens and dials on 127.0.0.1 only. Starts passing bytes through at once;
SIGUSR1 turns the delay on, SIGUSR2 off again (a clean baseline through the
same path). Runs until killed.
"""

import asyncio
import random
import signal
import sys
import time

# Whether chunks are delayed now (SIGUSR1 on, SIGUSR2 off).
SHAPING = {"on": False}


async def pump(reader, writer, delay_s, jitter_s, rng):
    """Copies reader to writer, each chunk sent no earlier than its arrival
    plus a drawn delay and never before the chunk ahead of it."""
    queue = asyncio.Queue()

    async def send():
        while True:
            due, data = await queue.get()
            if data is None:
                break
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
        writer.close()

    sender = asyncio.create_task(send())
    last_due = 0.0
    try:
        while True:
            data = await reader.read(65536)
            if not data:
                break
            delay = rng.uniform(delay_s - jitter_s, delay_s + jitter_s) if SHAPING["on"] else 0.0
            due = time.monotonic() + max(0.0, delay)
            last_due = max(last_due, due)
            queue.put_nowait((last_due, data))
    except (ConnectionError, OSError):
        pass
    queue.put_nowait((0.0, None))
    try:
        await sender
    except (ConnectionError, OSError):
        pass


async def main():
    listen, target, delay_ms, jitter_ms = (int(a) for a in sys.argv[1:5])
    delay_s, jitter_s = delay_ms / 1000, jitter_ms / 1000
    rng = random.Random(listen)

    async def handle(client_r, client_w):
        try:
            server_r, server_w = await asyncio.open_connection("127.0.0.1", target)
        except OSError:
            client_w.close()
            return
        await asyncio.gather(
            pump(client_r, server_w, delay_s, jitter_s, rng),
            pump(server_r, client_w, delay_s, jitter_s, rng),
        )

    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGUSR1, lambda: SHAPING.update(on=True))
    loop.add_signal_handler(signal.SIGUSR2, lambda: SHAPING.update(on=False))
    server = await asyncio.start_server(handle, "127.0.0.1", listen)
    print(f"relay 127.0.0.1:{listen} -> 127.0.0.1:{target}, {delay_ms}±{jitter_ms} ms on SIGUSR1", flush=True)
    async with server:
        await server.serve_forever()


if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    asyncio.run(main())
