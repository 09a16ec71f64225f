# One image for the api, the workers, the dashboard and (target `trainer`) the trainer.
#   docker build -t alva .                      # api, worker, dashboard: no torch
#   docker build --target trainer -t alva-trainer .
#   docker build --target hf -t alva-hf .        # workers with the local `hf` provider
# BASE_IMAGE: any Debian-based image with Python 3.11 on PATH as `python`/`pip` (the compose
# test passes one it builds with debootstrap, as no registry is reachable there).
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE} AS system
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# OpenCV (headless) needs glib; curl-free health checks use `alva ready`.
# /runs belongs to alva (uid 1000) in the image, so a new named volume mounted there starts with
# that owner (Docker copies the image directory's ownership and content into an empty volume):
# the trainer, which runs as alva, can write its runs.
RUN apt-get update && apt-get install -y --no-install-recommends libglib2.0-0 && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 1000 alva \
    && mkdir /runs && chown alva:alva /runs
WORKDIR /app
# The dependencies first, read from pyproject.toml (its own and those of the extras named), in
# layers that change only with pyproject.toml: a change of the code rebuilds in seconds.
COPY pyproject.toml ./

FROM system AS base-deps
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; print('\\n'.join(p['dependencies'] + p['optional-dependencies']['dashboard']))" > /tmp/requirements.txt && pip install -r /tmp/requirements.txt

# The whole tree, filtered by .dockerignore: every package of pyproject.toml (alva, service,
# worker, trainer, prompts, evaluation) is installed, so every `alva` command works.
FROM base-deps AS base
COPY . .
RUN pip install --no-deps .
USER alva
EXPOSE 8000
# SIGTERM: uvicorn drains, RQ workers finish their current job (warm shutdown).
STOPSIGNAL SIGTERM
CMD ["alva", "serve", "--host", "0.0.0.0", "--port", "8000"]

# torch comes from TORCH_INDEX_URL when given (set it to PyTorch's CPU wheel index for a small
# image), else from the default index.
FROM base-deps AS trainer
ARG TORCH_INDEX_URL=""
RUN if [ -n "$TORCH_INDEX_URL" ]; then pip install --index-url "$TORCH_INDEX_URL" torch==2.13.0; fi \
    && python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; print('\\n'.join(p['dependencies'] + p['optional-dependencies']['trainer']))" > /tmp/requirements.txt && pip install -r /tmp/requirements.txt
COPY . .
RUN pip install --no-deps .
USER alva
VOLUME ["/runs"]
CMD ["alva", "train", "--help"]

FROM base-deps AS hf
ARG TORCH_INDEX_URL=""
RUN if [ -n "$TORCH_INDEX_URL" ]; then pip install --index-url "$TORCH_INDEX_URL" torch==2.13.0; fi \
    && python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; print('\\n'.join(p['dependencies'] + p['optional-dependencies']['hf']))" > /tmp/requirements.txt && pip install -r /tmp/requirements.txt
COPY . .
RUN pip install --no-deps .
USER alva
CMD ["alva", "worker"]
