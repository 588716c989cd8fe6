"""The descriptor runtimes (OpenVINO, the default, against PyTorch eager, the reference), the
map's converted network, the device setting, and micro-batching under concurrency."""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from services.common.config import Settings
from services.common.images import read_image_file
from services.common.manifest import DescriptorSection
from services.common.mapstore import MapArtifact
from services.common.registry import MapRegistry
from services.contracts.stages import MapRef
from services.descriptor.batching import MicroBatcher
from services.descriptor.models import DEFAULT_MODEL, MODELS, build_model
from services.descriptor.preprocessing import Preprocess
from services.descriptor.runtime import CoreBudget, OpenVINONetwork, TorchNetwork, make_network
from services.descriptor.service import DescriptorService


@pytest.fixture(scope="module")
def model():
    return build_model(DEFAULT_MODEL)[0]


@pytest.mark.slow
def test_openvino_gives_the_reference_descriptor_at_odd_and_even_sizes(model, shared_data):
    """One conversion serves every size: the stride-2 "same" padding differs for odd and even
    sizes, and the graph must keep that (a trace at 64x64 alone would not)."""
    openvino = make_network(model, "test-openvino", runtime="openvino", settings=Settings(runtime="openvino"))
    torch_net = TorchNetwork(model)
    photo = read_image_file(shared_data / "pairs" / "sacre_coeur1.jpg")
    corridor = read_image_file(sorted((shared_data / "corridor" / "queries").iterdir())[0])
    for image, preprocess in [
        (photo, Preprocess("shorter_side", 97)),  # odd sizes at the stem
        (photo, Preprocess("shorter_side", 224)),
        (corridor, MODELS[DEFAULT_MODEL].preprocess),  # 480 x 640, the default on a small frame
        (photo, Preprocess("hard_resize", 131, width=190)),
    ]:
        batch = torch.stack([preprocess(image), preprocess(image[:, ::-1].copy())])
        cosine = (openvino(batch) * torch_net(batch)).sum(axis=1)
        assert cosine.min() >= 0.999, (preprocess, cosine)


def test_every_openvino_graph_computes_in_f32_whatever_the_cpu_offers(model):
    """OpenVINO's own default on a CPU with AVX512_BF16 or AMX is bf16; on such a CPU (a Zen 4
    VM) the descriptors fell below the reference agreement above and MCLoc's scores moved. The
    compiled graphs, the descriptor's two and MCLoc's dense features (f32 and int8), say f32."""
    from services.pose.features import DenseFeatures

    network = make_network(model, "test-openvino-f32", runtime="openvino", settings=Settings(runtime="openvino"))
    features = DenseFeatures("efficientnet_lite0", runtime="openvino")
    compiled = [network.latency, network.streams]
    for precision in ("f32", "int8"):
        features.prepare("s16", 72, 96, precision)
    compiled += list(features._openvino._compiled.values())
    hints = {str(graph.get_property("INFERENCE_PRECISION_HINT")) for graph in compiled}
    assert len(compiled) == 4 and hints == {"<Type: 'float32'>"}, hints


def test_the_map_carries_its_converted_network_and_serves_it(corridor_map, shared_data, monkeypatch):
    """The builder wrote the OpenVINO network into the map (checksummed like every file); the
    server reads it instead of converting, and both runtimes give the descriptors the map stores."""
    artifact = MapArtifact.open(corridor_map.path.parent.parent, "corridor", corridor_map.manifest.version)
    assert DescriptorSection.OPENVINO_FILE in artifact.manifest.files
    assert DescriptorSection.OPENVINO_WEIGHTS_FILE in artifact.manifest.files

    def no_conversion(model):
        raise AssertionError("the server converted although the map carries the converted network")

    monkeypatch.setattr(OpenVINONetwork, "convert", staticmethod(no_conversion))
    registry = MapRegistry(artifact.dir.parent.parent)
    ref = MapRef("corridor", artifact.version)
    stored = artifact.descriptors()
    for runtime in ("openvino", "torch"):
        service = DescriptorService(registry, Settings(runtime=runtime))
        for i in (0, 57):
            image = read_image_file(shared_data / "corridor" / "database" / artifact.images.path[i])
            assert float(service.extract(ref, image) @ stored[i]) >= 0.999, (runtime, i)


def test_device_and_runtime_settings_say_what_is_wrong(model):
    with pytest.raises(ValueError, match="VLOC_RUNTIME=torch"):
        make_network(model, "k", settings=Settings(runtime="openvino", device="cuda"))
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA device"):
            make_network(model, "k", settings=Settings(runtime="torch", device="cuda"))
    with pytest.raises(ValidationError):
        Settings(device="gpu")
    with pytest.raises(ValidationError):
        Settings(runtime="tensorrt")


def _images(shared_data, count):
    folder = sorted((shared_data / "corridor" / "queries").iterdir())
    preprocess = Preprocess("shorter_side", 64)
    return [preprocess(read_image_file(path)) for path in folder[:count]]


HELD = torch.zeros(3, 32, 32)  # a size no test image has


def holding(forward):
    """``forward``, except that a batch of HELD's size waits for ``release`` (the returned event)."""
    release = threading.Event()

    def forward_or_hold(batch):
        if batch.shape[-2:] == HELD.shape[-2:]:
            release.wait(60)
            return np.zeros((len(batch), 1280), np.float32)
        return forward(batch)

    return forward_or_hold, release


@contextlib.contextmanager
def another_caller_in_flight(batcher: MicroBatcher, release: threading.Event):
    """A caller held in the batcher's forward (``holding``), so that the callers under test find
    another in flight and wait the window for each other, as under load."""
    thread = threading.Thread(target=batcher, args=(HELD,))
    thread.start()
    deadline = time.monotonic() + 30
    while not batcher.batch_sizes and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        yield
    finally:
        release.set()
        thread.join(60)


def test_concurrent_callers_each_get_their_own_descriptor(model, shared_data):
    network = TorchNetwork(model)
    tensors = _images(shared_data, 12)
    alone = [network(t[None])[0] for t in tensors]  # the oracle: one forward per image
    forward, release = holding(network)
    batcher = MicroBatcher(forward, max_batch=4, window_s=0.2)
    results: dict[int, np.ndarray] = {}
    start = threading.Barrier(len(tensors))

    def call(i):
        start.wait()
        results[i] = batcher(tensors[i])

    threads = [threading.Thread(target=call, args=(i,)) for i in range(len(tensors))]
    with another_caller_in_flight(batcher, release):
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
    assert sorted(results) == list(range(len(tensors)))
    for i, row in results.items():
        assert float(row @ alone[i]) >= 0.9999, i
    # the requests were gathered: fewer forwards than callers, none above the maximum
    sizes = batcher.batch_sizes[1:]  # the held caller's forward first
    assert len(sizes) < len(tensors) and max(sizes) <= 4
    assert sum(sizes) == len(tensors)


def test_a_failing_image_fails_only_its_caller(model, shared_data):
    network = TorchNetwork(model)

    def refuses_nan(batch):
        if torch.isnan(batch).any():
            raise ValueError("NaN in the input")
        return network(batch)

    tensors = _images(shared_data, 4)
    tensors[2] = torch.full_like(tensors[2], float("nan"))
    forward, release = holding(refuses_nan)
    batcher = MicroBatcher(forward, max_batch=4, window_s=0.5)
    outcomes: dict[int, object] = {}

    def call(i):
        try:
            outcomes[i] = batcher(tensors[i])
        except ValueError as exc:
            outcomes[i] = exc

    threads = [threading.Thread(target=call, args=(i,)) for i in range(4)]
    with another_caller_in_flight(batcher, release):
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
    assert batcher.batch_sizes[1] == 4  # they were one batch (after the held caller's), then retried one by one
    assert isinstance(outcomes[2], ValueError)
    for i in (0, 1, 3):
        assert float(outcomes[i] @ network(tensors[i][None])[0]) >= 0.9999


def test_a_lone_caller_does_not_wait_the_window(model, shared_data):
    network = TorchNetwork(model)
    tensor = _images(shared_data, 1)[0]
    network(tensor[None])  # warm
    batcher = MicroBatcher(network, max_batch=8, window_s=5.0)
    start = time.monotonic()
    assert batcher(tensor).shape == (1280,)
    assert time.monotonic() - start < 2.5  # nobody else in flight: no one to wait for
    assert batcher.batch_sizes == [1]


def test_a_lone_inference_takes_every_core_and_one_behind_it_waits_for_one():
    budget = CoreBudget(2)
    entered = threading.Event()
    took_every_core: list[bool] = []

    def behind():
        with budget.hold(may_take_every_core=True) as every_core:
            took_every_core.append(every_core)
            entered.set()

    with budget.hold(may_take_every_core=True) as every_core:
        assert every_core  # nothing else running: the latency model
        thread = threading.Thread(target=behind)
        thread.start()
        assert not entered.wait(0.2)  # every core is taken: it waits instead of oversubscribing
    thread.join(5)
    assert took_every_core == [False]  # it queued behind another: one core, the throughput model
    with budget.hold(may_take_every_core=True) as every_core:
        assert every_core  # idle again


def test_inferences_together_never_hold_more_than_the_cores():
    budget, held, most = CoreBudget(2), [0], [0]
    count = threading.Lock()

    def caller(i):
        for j in range(30):
            with budget.hold(may_take_every_core=(i + j) % 3 != 0) as every_core:
                with count:
                    held[0] += 2 if every_core else 1
                    most[0] = max(most[0], held[0])
                time.sleep(0.001)
                with count:
                    held[0] -= 2 if every_core else 1

    threads = [threading.Thread(target=caller, args=(i,)) for i in range(12)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    assert held[0] == 0 and most[0] == 2


def test_callers_waiting_for_a_core_get_it_in_the_order_they_came():
    budget, order = CoreBudget(2), []
    with contextlib.ExitStack() as held:
        for _ in range(2):
            held.enter_context(budget.hold(may_take_every_core=False))  # both cores busy
        threads = []
        for i in range(5):

            def wait_for_a_core(i=i):
                with budget.hold(may_take_every_core=True) as every_core:
                    order.append((i, every_core))

            threads.append(threading.Thread(target=wait_for_a_core))
            threads[-1].start()
            deadline = time.monotonic() + 10
            while budget.waiting < i + 1 and time.monotonic() < deadline:  # queued before the next comes
                time.sleep(0.001)
        assert budget.waiting == 5
    for thread in threads:
        thread.join(10)
    assert order == [(i, False) for i in range(5)]


@pytest.mark.slow
def test_openvino_images_that_find_the_network_busy_get_their_lone_descriptor(model, shared_data):
    """An image that finds another inference running runs on one core (the throughput model)
    instead of every core (the latency model): the same descriptor either way. The other
    inference may be another network's (another map's model): they share the process's cores."""
    network = make_network(model, "test-openvino", runtime="openvino", settings=Settings(runtime="openvino"))
    other_network = make_network(model, "test-openvino", runtime="openvino", settings=Settings(runtime="openvino"))
    tensors = _images(shared_data, 6)
    alone = [network(t[None])[0] for t in tensors]
    ran: list[str] = []
    for name in ("_latency_requests", "_stream_requests"):
        requests = getattr(network, name)
        infer = requests.infer
        requests.infer = lambda images, infer=infer, name=name: ran.append(name) or infer(images)
    results: dict[int, np.ndarray] = {}
    threads = [threading.Thread(target=lambda i=i: results.update({i: network(tensors[i][None])[0]})) for i in range(6)]
    with other_network.cores.hold(may_take_every_core=False):  # another network's inference holds a core
        for thread in threads:
            thread.start()
        time.sleep(0.2)
    for thread in threads:
        thread.join(60)
    assert ran == ["_stream_requests"] * 6
    for i, row in results.items():
        assert float(row @ alone[i]) >= 0.9999, i
