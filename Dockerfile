# qnash in a container. No ENTRYPOINT: services run `qnash ...` exactly as typed on a host.
#   docker build -t qnash .                 # from PyPI, on python:3.11-slim
#   docker run --rm qnash qnash --help
# Offline (no registry, no PyPI in the build), as .ci/docker.sh does:
#   --build-arg BASE_IMAGE=localhost/pybase:bookworm \
#   --build-arg PIP_ARGS="--no-index --find-links /app/wheels"   (wheels/ in the context)
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
ARG PIP_ARGS=""

# A venv brings its own pip, also on a plain Debian base whose python3 has none.
RUN python3 -m venv /opt/venv
# Spelled out: an imported root filesystem may have no PATH to extend.
ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

# Dependencies in their own layer, so editing the code does not reinstall them.
# `wheel[s]` copies wheels/ if present and is simply skipped if not.
COPY pyproject.toml wheel[s] /app/wheels/
RUN python3 -c 'import tomllib; print("\n".join(tomllib.load(open("/app/wheels/pyproject.toml", "rb"))["project"]["dependencies"]))' > /app/wheels/requirements.txt \
 && pip install -q ${PIP_ARGS} -r /app/wheels/requirements.txt

# games/ (python games' modules, docs/games.md) comes with the rest; compose also mounts it
COPY . /app
RUN pip install -q ${PIP_ARGS} . && rm -rf build *.egg-info && qnash --help > /dev/null
CMD ["qnash", "--help"]
