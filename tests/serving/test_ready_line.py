"""``serve`` says when it is ready (issue 33, item 5): progress while it compiles its batch sizes (with a rate and
the time left), then one line naming the protocol, host and port once the port is open."""

import re
import threading
import time

from agra_jax.serve import main as serve_main
from agra_jax.serving.client import PolicyClient
from tests.helpers import demo_policy


def test_progress_then_one_ready_line(demo_checkpoint, capsys):
    args = [f"--checkpoint={demo_checkpoint}", "--port=0", "--max_batch=2", "--max_requests=1"]
    thread = threading.Thread(target=serve_main, args=(args,), daemon=True)
    thread.start()
    out, ready = "", None
    deadline = time.time() + 600
    while ready is None and time.time() < deadline and thread.is_alive():
        time.sleep(0.2)
        out += capsys.readouterr().out
        ready = re.search(r"^ready: http on http://127\.0\.0\.1:(\d+) ", out, re.M)
    assert ready, out
    assert re.search(r"\] 2/2 batch sizes compiled [\d.]+/s .* eta +0s", out), out  # rate and time left
    PolicyClient(port=int(ready[1]), timeout=300).infer(demo_policy(demo_checkpoint).example_observation(1))
    thread.join(timeout=60)  # --max_requests=1: it stops after the one request
    assert not thread.is_alive()
