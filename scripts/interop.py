#!/usr/bin/env python3
"""Interop check: a client from another gRPC stack (Python grpcio) submits a job and fetches it.

The stubs are generated at run time from proto/sylva/v1/*.proto with grpcio-tools, so this checks
that the .proto files alone are enough to talk to a sylva coordinator. It uploads a small scene
and its mesh through BlobService (FindMissing, then Write in chunks of at most 1 MiB), submits it
through RenderService.SubmitJob, follows WatchJob to the end, fetches the PNG and EXR outputs with
FetchResult and verifies their sha256 against the header. Every call presents a bearer token:
with --sylva the started coordinator gets a submit token for this client and a worker token for
its worker (and a call without the token must be refused); with --coordinator the token comes
from --token or SYLVA_TOKEN.

    pip install grpcio grpcio-tools
    cargo build -p sylva
    python3 scripts/interop.py --sylva target/debug/sylva        # starts its own coordinator + worker
    python3 scripts/interop.py --sylva target/debug/sylva --backend wgpu   # ... with a GPU worker
    python3 scripts/interop.py --coordinator 127.0.0.1:7400      # or uses a running farm

Exits non-zero on any failure.
"""

import argparse
import hashlib
import os
import pathlib
import secrets
import socket
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
CHUNK_BYTES = 1 << 20

TREE_OBJ = """\
v -0.2 -0.2 0
v 0.2 -0.2 0
v 0.2 0.2 0
v -0.2 0.2 0
v -0.2 -0.2 3
v 0.2 -0.2 3
v 0.2 0.2 3
v -0.2 0.2 3
v -1.5 0 2.5
v 1.5 0 2.5
v 1.5 0 5
v -1.5 0 5
usemtl bark
f 1 2 6 5
f 2 3 7 6
f 3 4 8 7
f 4 1 5 8
usemtl leaf
f 9 10 11 12
"""

SCENE = """\
[[species]]
name = "tree"
mesh = "tree.obj"

[[instances]]
species = "tree"
position = [0.0, 0.0, 0.0]

[[instances]]
species = "tree"
position = [2.5, 3.0, 0.0]
rotation_deg = 60.0

[camera]
position = [0.0, -12.0, 3.0]
look_at = [0.0, 0.0, 2.5]
width = 80
height = 48

[render]
tile_size = 16

[lighting]
lattice_size = 16
"""


def generate_stubs(out_dir):
    from grpc_tools import protoc

    protos = sorted(str(p.relative_to(ROOT / "proto")) for p in (ROOT / "proto/sylva/v1").glob("*.proto"))
    args = ["protoc", f"-I{ROOT / 'proto'}", f"--python_out={out_dir}", f"--grpc_python_out={out_dir}", *protos]
    if protoc.main(args) != 0:
        sys.exit("grpcio-tools could not compile the .proto files")
    sys.path.insert(0, str(out_dir))


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def digest_of(pb, data):
    return pb.Digest(sha256_hex=hashlib.sha256(data).hexdigest(), size_bytes=len(data))


def run(address, token):
    import grpc
    from sylva.v1 import blob_pb2, blob_pb2_grpc, common_pb2, render_pb2, render_pb2_grpc

    channel = grpc.insecure_channel(address)
    grpc.channel_ready_future(channel).result(timeout=30)
    blobs = blob_pb2_grpc.BlobServiceStub(channel)
    render = render_pb2_grpc.RenderServiceStub(channel)
    # Every call presents the bearer token (when the farm has tokens).
    auth = (("authorization", f"Bearer {token}"),) if token else ()

    if token:
        # Without the token the coordinator must refuse the caller.
        try:
            render.ListJobs(render_pb2.ListJobsRequest())
            sys.exit("ListJobs without a token succeeded on a farm with tokens")
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.UNAUTHENTICATED:
                sys.exit(f"ListJobs without a token returned {e.code()}")
        print("a call without the token is refused: UNAUTHENTICATED")

    scene = SCENE.encode()
    mesh = TREE_OBJ.encode()
    scene_digest = digest_of(common_pb2, scene)
    mesh_digest = digest_of(common_pb2, mesh)
    by_hex = {scene_digest.sha256_hex: scene, mesh_digest.sha256_hex: mesh}

    missing = blobs.FindMissing(
        blob_pb2.FindMissingRequest(digests=[scene_digest, mesh_digest]), metadata=auth
    ).missing
    for d in missing:
        data = by_hex[d.sha256_hex]

        def chunks(d=d, data=data):
            for i in range(0, max(len(data), 1), CHUNK_BYTES):
                yield blob_pb2.WriteRequest(digest=d if i == 0 else None, data=data[i : i + CHUNK_BYTES])

        blobs.Write(chunks(), metadata=auth)
    print(f"uploaded {len(missing)} blob(s)")

    # A hostile request first: an unknown job must be NOT_FOUND.
    try:
        render.GetJob(render_pb2.GetJobRequest(job_id="job-999999"), metadata=auth)
        sys.exit("GetJob of an unknown job succeeded")
    except grpc.RpcError as e:
        if e.code() != grpc.StatusCode.NOT_FOUND:
            sys.exit(f"GetJob of an unknown job returned {e.code()}")

    job = render.SubmitJob(
        render_pb2.SubmitJobRequest(
            scene=scene_digest,
            assets=[render_pb2.Asset(path="tree.obj", digest=mesh_digest)],
            name="interop.py",
        ),
        metadata=auth,
    )
    print(f"submitted {job.job_id}: {job.tiles_total} tiles")
    final = None
    for event in render.WatchJob(
        render_pb2.WatchJobRequest(job_id=job.job_id), timeout=300, metadata=auth
    ):
        if event.HasField("finished"):
            final = event.finished
            break
    if final is None or final.state != render_pb2.JOB_STATE_SUCCEEDED:
        sys.exit(f"job did not succeed: {final}")
    if final.progress.tiles_done != job.tiles_total:
        sys.exit(f"{final.progress.tiles_done} of {job.tiles_total} tiles done")

    for fmt, magic in (("png", b"\x89PNG"), ("exr", b"\x76\x2f\x31\x01")):
        header, data = None, bytearray()
        for part in render.FetchResult(
            render_pb2.FetchResultRequest(job_id=job.job_id, format=fmt), metadata=auth
        ):
            if part.HasField("header"):
                header = part.header
            else:
                data.extend(part.data)
        if header is None or hashlib.sha256(data).hexdigest() != header.sha256_hex or len(data) != header.size_bytes:
            sys.exit(f"{fmt} output failed verification")
        if not data.startswith(magic):
            sys.exit(f"{fmt} output does not start with the {fmt} signature")
        print(f"fetched {header.name}: {len(data)} bytes, sha256 verified")
    print("interop OK")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--coordinator", help="host:port of a running coordinator with workers")
    ap.add_argument("--sylva", help="path of the sylva binary: start a coordinator and a worker for the run")
    ap.add_argument("--backend", choices=["cpu", "wgpu"], default="cpu",
                    help="with --sylva: the started worker's backend (default cpu)")
    ap.add_argument("--token", default=os.environ.get("SYLVA_TOKEN"),
                    help="with --coordinator: the submit token to present (default: $SYLVA_TOKEN)")
    args = ap.parse_args()
    if not args.coordinator and not args.sylva:
        ap.error("give --coordinator or --sylva")
    with tempfile.TemporaryDirectory() as tmp:
        generate_stubs(pathlib.Path(tmp))
        children = []
        try:
            address = args.coordinator
            token = args.token
            if args.sylva:
                port = free_port()
                address = f"127.0.0.1:{port}"
                env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "warn"))
                # The started farm has tokens: this client submits, the worker has its own.
                token = secrets.token_hex(16)
                worker_token = secrets.token_hex(16)
                coordinator_env = dict(
                    env, SYLVA_COORDINATOR_TOKENS=f"submit:interop:{token},worker:interop-worker:{worker_token}"
                )
                children.append(
                    subprocess.Popen([args.sylva, "coordinator", "--listen", address, "--ephemeral"],
                                     env=coordinator_env)
                )
                env = dict(env, SYLVA_TOKEN=worker_token)
                time.sleep(0.3)
                children.append(
                    subprocess.Popen(
                        [args.sylva, "worker", "--coordinator", f"http://{address}", "--backend", args.backend,
                         "--cache-dir", str(pathlib.Path(tmp) / "cache")],
                        env=env,
                    )
                )
            if args.sylva:
                # A worker that cannot start (no adapter for --backend wgpu) would leave the job
                # waiting; fail at once instead.
                time.sleep(1.0)
                if children[-1].poll() is not None:
                    sys.exit(f"the {args.backend} worker exited at start (status {children[-1].returncode})")
                print(f"worker backend: {args.backend}")
            run(address, token)
        finally:
            for c in reversed(children):
                c.terminate()
                try:
                    c.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    c.kill()


if __name__ == "__main__":
    main()
