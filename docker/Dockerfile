# CPU image of PREFORL: the Ray head, the Ray workers, the MLflow server and the sweep driver.
#   docker build -f docker/Dockerfile -t preforl:cpu .      (from the repository root)
FROM python:3.11.11-slim-bookworm

# EGL + Mesa (llvmpipe) for MuJoCo offscreen rendering without a display; tini reaps Ray's
# processes as PID 1.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri \
       libglib2.0-0 tini \
    && rm -rf /var/lib/apt/lists/*

ENV MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    MINARI_DATASETS_PATH=/data/datasets

RUN useradd --create-home --uid 1000 preforl \
    && mkdir -p /opt/venv /app /data/datasets /data/ray /data/mlflow/db /data/mlflow/artifacts \
    && chown -R preforl:preforl /opt/venv /app /data
USER 1000
WORKDIR /app
RUN python -m venv /opt/venv

# A CPU torch first, so that the project's torch>=2.4 does not pull a CUDA build.
ARG TORCH_VERSION=2.13.0
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch==${TORCH_VERSION}"

COPY --chown=1000:1000 pyproject.toml README.md ./
COPY --chown=1000:1000 preforl preforl
COPY --chown=1000:1000 sweeps sweeps
COPY --chown=1000:1000 tracking tracking
RUN pip install . \
    && python -c "import mujoco, metaworld, minari, faiss, torch; assert not torch.version.cuda"

ENTRYPOINT ["tini", "--"]
CMD ["python", "sweeps/run.py", "--help"]
