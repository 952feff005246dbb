"""A real S3 protocol server on loopback for the object-storage checks: moto_server from
PyPI, path-style requests over plain HTTP, its request log kept for the checks to read.

    with MotoS3() as s3:
        s3.env        # the environment harl and boto3 need (AWS_ENDPOINT_URL, ...)
        s3.client     # a boto3 client on it
        s3.requests() # the request lines moto has logged so far
"""

import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MotoS3:
    def __init__(self, bucket="harl"):
        self.bucket = bucket
        self.port = free_port()
        self.endpoint = f"http://127.0.0.1:{self.port}"
        self.env = dict(os.environ)
        self.env.update({
            "AWS_ACCESS_KEY_ID": "testing",
            "AWS_SECRET_ACCESS_KEY": "testing",
            "AWS_DEFAULT_REGION": "us-east-1",
            "AWS_ENDPOINT_URL": self.endpoint,
            "AWS_ALLOW_HTTP": "true",
        })
        for k in ("AWS_SESSION_TOKEN", "AWS_PROFILE"):
            self.env.pop(k, None)

    def __enter__(self):
        self.log = tempfile.NamedTemporaryFile("w+", suffix=".moto.log", delete=False)
        exe = os.path.join(os.path.dirname(sys.executable), "moto_server")
        cmd = [exe] if os.path.exists(exe) else [sys.executable, "-m", "moto.server"]
        self.proc = subprocess.Popen(cmd + ["-H", "127.0.0.1", "-p", str(self.port)], stdout=self.log,
                                     stderr=subprocess.STDOUT, env=self.env)
        deadline = time.time() + 60
        while True:
            try:
                urllib.request.urlopen(self.endpoint + "/moto-api/", timeout=1)
                break
            except Exception:
                if time.time() > deadline or self.proc.poll() is not None:
                    raise RuntimeError(f"moto_server did not start: {open(self.log.name).read()[-2000:]}")
                time.sleep(0.2)
        import boto3
        from botocore.config import Config
        self.client = boto3.client("s3", endpoint_url=self.endpoint, region_name="us-east-1",
                                   aws_access_key_id="testing", aws_secret_access_key="testing",
                                   config=Config(s3={"addressing_style": "path"}))
        self.client.create_bucket(Bucket=self.bucket)
        return self

    def __exit__(self, *exc):
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        os.unlink(self.log.name)

    def url(self, key):
        return f"s3://{self.bucket}/{key}"

    def requests(self):
        with open(self.log.name) as f:
            return [line for line in f if '"' in line and "HTTP/1.1" in line]

    def keys(self, prefix=""):
        out = []
        for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=prefix):
            out.extend(o["Key"] for o in page.get("Contents", []))
        return sorted(out)

    def pending_uploads(self):
        return self.client.list_multipart_uploads(Bucket=self.bucket).get("Uploads", [])

    def get(self, key, path):
        self.client.download_file(self.bucket, key, path)

    def put(self, path, key):
        self.client.upload_file(path, self.bucket, key)
