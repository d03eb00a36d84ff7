#!/usr/bin/env python3
"""Interop check: a client from another gRPC stack (Python grpcio) submits a job and fetches it.

The stubs are generated at run time from proto/sylva/v1/*.proto with grpcio-tools, so this checks
that the .proto files alone are enough to talk to a sylva coordinator. It uploads a small scene
and its mesh through BlobService (FindMissing, then Write in chunks of at most 1 MiB), submits it
through RenderService.SubmitJob, follows WatchJob to the end, fetches the PNG and EXR outputs with
FetchResult and verifies their sha256 against the header. Every call presents a bearer token,
read as sylva's own clients read it: the first line of --token-file, else SYLVA_TOKEN. With --ca
the client talks TLS and trusts only that CA.

With --sylva the script starts a coordinator with a token file (--tokens) holding a submit token
for this client, which it writes to a file of its own and reads back as --token-file is read, and
a worker token for its worker (given as SYLVA_TOKEN); a call without the token must be refused. When the openssl
command is found, the coordinator also serves TLS with a certificate for 127.0.0.1 signed by a
CA made for the run, and the client and the worker trust only that CA; without openssl the run
says so and uses plain TCP.

    pip install grpcio grpcio-tools
    cargo build -p sylva
    python3 scripts/interop.py --sylva target/debug/sylva        # starts its own coordinator + worker
    python3 scripts/interop.py --sylva target/debug/sylva --backend wgpu   # ... with a GPU worker
    python3 scripts/interop.py --coordinator 127.0.0.1:7400 --token-file alice.token --ca ca.pem
                                                                 # or uses a running farm

Exits non-zero on any failure.
"""

import argparse
import hashlib
import os
import pathlib
import secrets
import shutil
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


def read_token(path):
    """The token in the first line of `path`, as `sylva submit --token-file` reads it."""
    lines = pathlib.Path(path).read_text().splitlines()
    token = lines[0].strip() if lines else ""
    if not token or not all(33 <= ord(c) <= 126 for c in token):
        sys.exit(f"{path}: a token must be non-empty printable ASCII without spaces")
    return token


# A minimal openssl configuration, so that the certificates do not depend on the system's.
OPENSSL_CONFIG = """\
[req]
distinguished_name = dn
prompt = no
[dn]
CN = sylva interop
[ca]
basicConstraints = critical, CA:TRUE
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
[head]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = serverAuth
subjectAltName = IP:127.0.0.1
"""


def make_tls_files(out_dir):
    """A CA made for the run and a certificate for 127.0.0.1 signed by it, made with the openssl
    command: (CA PEM, certificate PEM, key PEM) paths, or None without openssl."""
    openssl = shutil.which("openssl")
    if openssl is None:
        return None
    d = pathlib.Path(out_dir)
    config = d / "openssl.cnf"
    config.write_text(OPENSSL_CONFIG)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-config", config]

    def openssl_run(*args):
        done = subprocess.run([openssl, *map(str, args)], capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"openssl {args[0]} failed: {done.stderr.strip()}")

    openssl_run("req", "-x509", *ec, "-extensions", "ca", "-subj", "/CN=sylva interop CA",
                "-days", "1", "-keyout", d / "ca.key", "-out", d / "ca.pem")
    openssl_run("req", "-new", *ec, "-subj", "/CN=127.0.0.1", "-keyout", d / "head.key",
                "-out", d / "head.csr")
    openssl_run("x509", "-req", "-in", d / "head.csr", "-CA", d / "ca.pem", "-CAkey", d / "ca.key",
                "-set_serial", "1", "-days", "1", "-extfile", config, "-extensions", "head",
                "-out", d / "head.pem")
    return d / "ca.pem", d / "head.pem", d / "head.key"


def digest_of(pb, data):
    return pb.Digest(sha256_hex=hashlib.sha256(data).hexdigest(), size_bytes=len(data))


def run(address, token, ca=None):
    import grpc
    from sylva.v1 import blob_pb2, blob_pb2_grpc, common_pb2, render_pb2, render_pb2_grpc

    if ca:
        credentials = grpc.ssl_channel_credentials(root_certificates=pathlib.Path(ca).read_bytes())
        channel = grpc.secure_channel(address, credentials)
    else:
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
    ap.add_argument("--token-file",
                    help="with --coordinator: file whose first line is the submit token to present "
                         "(default: $SYLVA_TOKEN)")
    ap.add_argument("--ca", help="with --coordinator: PEM CA certificate that signed the coordinator's "
                                 "certificate (talk TLS)")
    args = ap.parse_args()
    if not args.coordinator and not args.sylva:
        ap.error("give --coordinator or --sylva")
    if args.sylva and (args.token_file or args.ca):
        ap.error("--token-file and --ca go with --coordinator (--sylva makes its own)")
    with tempfile.TemporaryDirectory() as tmp:
        generate_stubs(pathlib.Path(tmp))
        children = []
        try:
            address = args.coordinator
            ca = args.ca
            token_file = args.token_file
            if args.sylva:
                port = free_port()
                address = f"127.0.0.1:{port}"
                env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "warn"))
                env.pop("SYLVA_COORDINATOR_TOKENS", None)
                # The started farm has a token file: this client submits, the worker has its own.
                client_token = secrets.token_hex(16)
                worker_token = secrets.token_hex(16)
                tokens = pathlib.Path(tmp) / "farm-tokens.toml"
                tokens.write_text(
                    f'[[tokens]]\nname = "interop"\nrole = "submit"\ntoken = "{client_token}"\n\n'
                    f'[[tokens]]\nname = "interop-worker"\nrole = "worker"\ntoken = "{worker_token}"\n'
                )
                token_file = pathlib.Path(tmp) / "interop.token"
                token_file.write_text(client_token + "\n")
                coordinator = [args.sylva, "coordinator", "--listen", address, "--ephemeral",
                               "--tokens", str(tokens)]
                worker_tls, scheme = [], "http"
                tls = make_tls_files(tmp)
                if tls:
                    ca, cert, key = tls
                    coordinator += ["--tls-cert", str(cert), "--tls-key", str(key)]
                    worker_tls, scheme = ["--ca", str(ca)], "https"
                    print("TLS: a certificate for 127.0.0.1 signed by a CA made for the run")
                else:
                    print("openssl not found: the started coordinator serves plain TCP (tokens only)")
                children.append(subprocess.Popen(coordinator, env=env))
                env = dict(env, SYLVA_TOKEN=worker_token)
                time.sleep(0.3)
                children.append(
                    subprocess.Popen(
                        [args.sylva, "worker", "--coordinator", f"{scheme}://{address}", *worker_tls,
                         "--backend", args.backend, "--cache-dir", str(pathlib.Path(tmp) / "cache")],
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
            token = read_token(token_file) if token_file else os.environ.get("SYLVA_TOKEN", "").strip()
            run(address, token or None, ca)
        finally:
            for c in reversed(children):
                c.terminate()
                try:
                    c.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    c.kill()


if __name__ == "__main__":
    main()
