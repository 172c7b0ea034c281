"""Imported before every test module: the generator package first, so that its BLAS kernel pin
(``generator._pin_blas_kernels``) precedes numpy's import, as in the CLIs."""

import pytest  # pytest does not import numpy

import generator  # noqa: F401


@pytest.fixture
def pose_found(monkeypatch):
    """For tests of what ``trainer predict`` writes with a barely trained checkpoint: its matches are random, so
    RANSAC finds no valid pose and ``predict`` exits 1 without writing one (``tests/test_predict_no_pose.py``); with
    this fixture the solver's pose counts as found."""
    import trainer.eval.solve as solve

    real = solve._solve

    def solve_valid(*args, **kwargs):
        T, info = real(*args, **kwargs)
        return T, {**info, "valid": True}

    monkeypatch.setattr(solve, "_solve", solve_valid)


#: The bucket the ``s3`` fixture makes (tests/test_remote.py, tests/test_bop_webdataset_url.py).
S3_BUCKET = "shapenet6d-test"


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server on a free loopback port (per test module), dummy credentials in the environment and the
    bucket ``S3_BUCKET`` made; yields the fsspec file system. Skipped, saying why, only when moto's server or s3fs
    cannot be imported."""
    try:
        import s3fs  # noqa: F401 (imported again below)
        from moto.server import ThreadedMotoServer
    except ImportError as e:
        pytest.skip(f"the S3 tests need moto[server] and s3fs (pip install -e '.[dev]'): {e}")
    import logging
    import os

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    port = server._server.server_address[1]
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL_S3": f"http://127.0.0.1:{port}"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import fsspec
    import s3fs

    # fsspec caches file-system instances by their arguments, not the environment: one made for another module's
    # server (another port) would be reused by the code under test. Forget them at both ends.
    s3fs.S3FileSystem.clear_instance_cache()
    fs = fsspec.filesystem("s3", skip_instance_cache=True)
    fs.makedirs(S3_BUCKET, exist_ok=True)  # moto keeps its buckets process-wide, across servers
    try:
        yield fs
    finally:
        server.stop()
        s3fs.S3FileSystem.clear_instance_cache()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
