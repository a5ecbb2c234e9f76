# ORBIT platform server image: `orbit serve` (FastAPI + static web pages) on CPU.
#
#   docker build -t orbit-hmi .
#   docker run -p 8000:8000 -v orbit-data:/data orbit-hmi
#
# The default database is SQLite in the /data volume. For many participants at
# once, run several containers against one PostgreSQL (see docs/deploy.md):
#   docker run ... orbit-hmi --host 0.0.0.0 --port 8000 --db postgresql://orbit:secret@db/orbit --runs-dir /data/runs

# ---- build stage: a virtual environment with CPU-only torch and the project ----
FROM python:3.11-slim AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

# CPU wheels only: a bare `torch` requirement from the default index pulls a
# multi-GB CUDA build. The version is pinned to the one the project is tested with.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"

WORKDIR /src
# Dependencies first (cached while only the source changes) ...
COPY pyproject.toml README.md ./
# ... then the packages themselves; .dockerignore keeps .venv, tests, results out.
COPY interface ./interface
COPY gaze ./gaze
COPY server ./server
COPY web ./web
COPY studies ./studies
# Non-editable install: the image needs no /src at run time. The project's own
# version ranges live in pyproject.toml (DL3013 asks for pins on named packages).
# hadolint ignore=DL3013
RUN pip install ".[postgres,stats]"

# ---- run stage: the venv only, as an unprivileged user ----
FROM python:3.11-slim

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    OMP_NUM_THREADS=1

COPY --from=build /opt/venv /opt/venv

# A fixed uid so a bind-mounted /data can be chowned on the host to match.
RUN groupadd --gid 10001 orbit \
    && useradd --uid 10001 --gid orbit --home-dir /home/orbit --create-home --shell /usr/sbin/nologin orbit \
    && mkdir -p /data \
    && chown orbit:orbit /data

USER 10001:10001
WORKDIR /home/orbit

# Episodes, calibrations, surveys (SQLite file) and checkpoints live here.
VOLUME ["/data"]
EXPOSE 8000

# /healthz is the server's liveness endpoint (server/app.py). Python's urllib
# keeps curl out of the image. The probe assumes the server listens on port 8000.
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).read()"]

# Arguments given to `docker run IMAGE ...` replace CMD (give the whole list, keep
# --host 0.0.0.0 --port 8000); ORBIT_TOKEN sets the experimenter token.
ENTRYPOINT ["orbit", "serve"]
CMD ["--host", "0.0.0.0", "--port", "8000", "--db", "sqlite:////data/orbit.db", "--runs-dir", "/data/runs"]
