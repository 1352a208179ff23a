"""A See&Trek request reaches a real OpenAI-compatible server and gets an answer.

`transformers serve FOLDER --host 127.0.0.1 --port FREE --device cpu` serves the tiny random Qwen2-VL of
tests/tiny_hf.py, saved to a temporary folder; the `openai` client sends it :func:`openai_messages` of a real
SeeTrekResult: the K + 2 images as ``data:image/png;base64`` URLs, then the spatial prompt. The server runs in a
session of its own (its model runs in a spawned child process) and is always stopped, its whole process group with it.

Needs `transformers[serving]`: openai, fastapi and uvicorn, and accelerate, without which the model does not load
(the server always passes a `device_map`, `--device cpu` included).
"""

from __future__ import annotations

import base64
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

for _module in ("transformers", "openai", "fastapi", "uvicorn", "accelerate", "psutil"):
    pytest.importorskip(_module, reason="`transformers serve` needs transformers[serving]")

import psutil  # noqa: E402

from tiny_hf import build, placeholder_count  # noqa: E402
from seetrek_torch import SeeTrek  # noqa: E402
from seetrek_torch.encoding.presets import config_from_preset  # noqa: E402
from seetrek_torch.hf import SeeTrekProcessor, openai_messages  # noqa: E402

FAMILY = "qwen2_vl"
QUESTION = "How many chairs are in the room?"
SETTINGS = dict(keyframes=4, detector_size=320)  # as in tests/test_hf.py
# every wait is bounded, and nothing is retried
START_TIMEOUT = 120.0  # seconds for the server to load the model and answer /health (12 to 18 s on 2 cores)
REQUEST_TIMEOUT = 60.0  # seconds per chat request (well under 1 s)
STOP_TIMEOUT = 20.0  # seconds for SIGTERM, then as many for SIGKILL (about 2 s)
REQUESTS = 2  # two greedy answers, which must agree
MAX_TOKENS = 3  # without it the server generates up to 1024 tokens; a random model never ends by itself


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """tiny_hf's Qwen2-VL and its processor, saved the way the server loads them."""
    processor, model = build(FAMILY)
    folder = tmp_path_factory.mktemp("tiny-qwen2-vl")
    processor.save_pretrained(folder)
    model.save_pretrained(folder)  # with config.architectures and generation_config.json (greedy, eos <|im_end|>)
    return folder


class Server:
    """`transformers serve` of one pinned model, on loopback, in a process group of its own."""

    def __init__(self, model: Path, folder: Path) -> None:
        self.model, self.log = model, folder / "serve.log"
        self.port = _free_port()
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "HF_HOME": str(folder / "hf_home"),
               # the CLI asks PyPI for a newer transformers once a day, by HF_HOME's stamp: never here
               "HF_HUB_DISABLE_UPDATE_CHECK": "1", "HF_HUB_DISABLE_TELEMETRY": "1",
               "TOKENIZERS_PARALLELISM": "false", "PYTHONUNBUFFERED": "1"}
        # the venv's `transformers` console script, run by this interpreter
        launcher = "import sys; from transformers.cli.transformers import main; sys.argv[0] = 'transformers'; main()"
        command = [sys.executable, "-c", launcher, "serve", str(model), "--host", "127.0.0.1", "--port", str(self.port),
                   "--device", "cpu", "--log-level", "info"]
        with open(self.log, "w") as log:
            self.process = subprocess.Popen(command, env=env, stdin=subprocess.DEVNULL, stdout=log,
                                            stderr=subprocess.STDOUT, start_new_session=True)
        self.pgid = self.process.pid  # start_new_session: the server leads its own group
        self.started = time.monotonic()

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-4000:]

    def wait_ready(self) -> float:
        """Seconds from the start until /health is ok; a pinned model is loaded before the port opens."""
        while time.monotonic() - self.started < START_TIMEOUT:
            if self.process.poll() is not None:
                raise AssertionError(f"the server exited with {self.process.returncode}:\n{self.tail()}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/health", timeout=2) as response:
                    if json.loads(response.read()).get("status") == "ok":
                        return time.monotonic() - self.started
            except OSError:
                pass
            time.sleep(0.2)
        raise AssertionError(f"the server was not ready after {START_TIMEOUT} s:\n{self.tail()}")

    def group(self) -> list[psutil.Process]:
        """The live processes of the server's group: the CLI, its spawned model process, the resource tracker."""
        found = []
        for process in psutil.process_iter():
            try:
                if os.getpgid(process.pid) == self.pgid:
                    found.append(process)
            except (ProcessLookupError, psutil.Error):
                continue
        return found

    def stop(self) -> None:
        """SIGTERM to the whole group (about 2 s to a clean exit), SIGKILL to whatever outlives STOP_TIMEOUT."""
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.pgid, sig)
            except ProcessLookupError:
                break
            deadline = time.monotonic() + STOP_TIMEOUT
            while time.monotonic() < deadline and _group_alive(self.pgid):  # the group outlives its leader a moment
                self.process.poll()  # reaps the leader, our child
                time.sleep(0.1)
            if not _group_alive(self.pgid):
                break
        self.process.wait(timeout=STOP_TIMEOUT)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def server(checkpoint, tmp_path):
    """The server, started but not waited for: the test makes its See&Trek result while the model loads."""
    served = Server(checkpoint, tmp_path)
    try:
        yield served
    finally:
        served.stop()  # a no-op when the test has stopped it
        assert not _group_alive(served.pgid), served.group()


def _png(url: str) -> torch.Tensor:
    head, _, data = url.partition(",")
    assert head == "data:image/png;base64", head
    return torch.from_numpy(np.array(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB"))).permute(2, 0, 1)


def test_served_model_answers_a_seetrek_request(server, checkpoint, built_detector, short_videos, analysis_cache_dir):
    from openai import OpenAI
    from transformers import AutoProcessor

    processor = AutoProcessor.from_pretrained(checkpoint)  # what the server loads
    wrapped = SeeTrekProcessor(processor, SeeTrek(config_from_preset(FAMILY, **SETTINGS)), cache_dir=analysis_cache_dir)
    encoding = time.monotonic()
    result = wrapped.encode(short_videos[0])
    encode_seconds = time.monotonic() - encoding
    images = result.images()
    assert len(images) == result.keyframes.shape[0] + 2 == SETTINGS["keyframes"] + 2

    messages = openai_messages(result, QUESTION)
    assert [m["role"] for m in messages] == ["user"]
    content = messages[0]["content"]
    assert [part["type"] for part in content] == ["image_url"] * len(images) + ["text"]
    for part, image in zip(content, images):  # PNG: the exact pixels
        assert torch.equal(_png(part["image_url"]["url"]), image)
    text = content[-1]["text"]
    assert text.endswith("\n" + QUESTION) and f"Frame {int(result.keyframe_indices[0])}: (" in text

    # The prompt the server must build: the same images and text through the same processor. The server turns each
    # image_url part into {"type": "image", "url": ...}, which tiny_hf's template renders as one <|image_pad|>.
    local = processor.apply_chat_template(
        [{"role": "user", "content": [{"type": "image", "image": Image.fromarray(image.permute(1, 2, 0).numpy())}
                                      for image in images] + [{"type": "text", "text": text}]}],
        add_generation_prompt=True, tokenize=True, return_dict=True, return_tensors="pt")
    assert local["image_grid_thw"].shape[0] == len(images)
    assert int((local["input_ids"] == processor.image_token_id).sum()) == placeholder_count(FAMILY, processor, local)
    prompt_tokens = local["input_ids"].shape[-1]

    start_seconds = server.wait_ready()
    group = server.group()
    assert server.process.pid in {p.pid for p in group} and len(group) >= 2, group  # the CLI and its model process
    listening = {(c.laddr.ip, c.laddr.port) for p in group for c in p.net_connections(kind="inet")
                 if c.status == psutil.CONN_LISTEN}
    assert listening == {("127.0.0.1", server.port)}, listening  # loopback only

    client = OpenAI(base_url=f"http://127.0.0.1:{server.port}/v1", api_key="unused", timeout=REQUEST_TIMEOUT,
                    max_retries=0)
    answers, seconds = [], []
    for _ in range(REQUESTS):
        sent = time.monotonic()
        # a pinned server takes exactly the model string of its command line
        completion = client.chat.completions.create(model=str(checkpoint), messages=messages, max_tokens=MAX_TOKENS,
                                                    temperature=0)
        seconds.append(time.monotonic() - sent)
        choice = completion.choices[0]
        assert choice.message.role == "assistant" and isinstance(choice.message.content, str)
        assert choice.finish_reason in ("length", "stop")
        assert 1 <= completion.usage.completion_tokens <= MAX_TOKENS
        assert completion.usage.prompt_tokens == prompt_tokens  # all K + 2 images reached the model, expanded
        answers.append(choice.message.content)
    assert len(set(answers)) == 1, answers  # greedy
    stopping = time.monotonic()
    server.stop()
    stop_seconds = time.monotonic() - stopping
    assert server.process.returncode is not None
    assert not _group_alive(server.pgid) and not server.group()  # nothing of its group is left
    assert not [p for p in group if p.is_running()], group
    print(f"\nSee&Trek {encode_seconds:.1f} s while the server started; server ready {start_seconds:.1f} s after its "
          f"start; requests {[round(s, 3) for s in seconds]} s; stopped in {stop_seconds:.1f} s; {len(images)} images, "
          f"prompt {prompt_tokens} tokens; answer {answers[0]!r}")
