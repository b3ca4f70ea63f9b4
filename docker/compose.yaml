# PREFORL on one Docker host: an MLflow tracking server, a Ray head, scalable Ray workers and a
# one-shot sweep driver. Only the MLflow UI is published, on 127.0.0.1; the services reach each
# other on the project's private network.
#   docker compose -f docker/compose.yaml up -d --scale ray-worker=4
#   docker compose -f docker/compose.yaml run --rm sweep --suite metaworld --profile quick
#   open http://127.0.0.1:5000        (MLflow UI; ssh -L 5000:127.0.0.1:5000 HOST from afar)

x-preforl: &preforl
  image: preforl:cpu
  build:
    context: ..
    dockerfile: docker/Dockerfile
  shm_size: 2gb            # Ray's object store lives in /dev/shm
  volumes:
    - ray-results:/data/ray   # Tune's --storage: every node writes checkpoints here

services:
  mlflow:
    <<: *preforl
    volumes:
      - mlflow-db:/data/mlflow/db
      - mlflow-artifacts:/data/mlflow/artifacts
    # Host headers it answers: the sweep (mlflow:5000), its health check, the browser on the
    # published port.
    command: >-
      mlflow server --host 0.0.0.0 --port 5000 --workers 1
      --backend-store-uri sqlite:////data/mlflow/db/mlflow.db
      --artifacts-destination /data/mlflow/artifacts
      --allowed-hosts mlflow:5000,127.0.0.1:5000,localhost:${MLFLOW_PORT:-5000},127.0.0.1:${MLFLOW_PORT:-5000}
    ports:
      - "127.0.0.1:${MLFLOW_PORT:-5000}:5000"
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 30s
    restart: unless-stopped

  ray-head:
    <<: *preforl
    # No CPUs by default: trials run on the workers, the head only schedules.
    command: >-
      ray start --head --block --port 6379 --num-cpus ${HEAD_CPUS:-0}
      --include-dashboard false --disable-usage-stats
    healthcheck:
      test: ["CMD", "ray", "health-check", "--address", "127.0.0.1:6379"]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 30s
    restart: unless-stopped

  ray-worker:
    <<: *preforl
    command: >-
      ray start --address ray-head:6379 --block --num-cpus ${WORKER_CPUS:-2}
      --disable-usage-stats
    deploy:
      replicas: ${RAY_WORKERS:-2}
    depends_on:
      ray-head:
        condition: service_healthy
    restart: unless-stopped

  # GPU workers from the CUDA image: docker compose --profile gpu up -d --scale ray-gpu-worker=N
  ray-gpu-worker:
    <<: *preforl
    image: preforl:cuda
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    profiles: [gpu]
    command: >-
      ray start --address ray-head:6379 --block --num-cpus ${WORKER_CPUS:-2}
      --num-gpus ${WORKER_GPUS:-1} --disable-usage-stats
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: ${WORKER_GPUS:-1}
              capabilities: [gpu, graphics]
    depends_on:
      ray-head:
        condition: service_healthy
    restart: unless-stopped

  # One-shot: joins the cluster as a 0-CPU node (a Ray driver runs on a node), runs the sweep,
  # exits. Arguments after the service name replace the default sweep.
  sweep:
    <<: *preforl
    profiles: [sweep]
    entrypoint:
      - tini
      - --
      - sh
      - -c
      - >-
        ray start --address ray-head:6379 --num-cpus 0 --disable-usage-stats &&
        exec python sweeps/run.py --address ray-head:6379 --tracking-uri http://mlflow:5000
        --storage /data/ray "$$@"
      - sweep
    command: ["--suite", "metaworld", "--profile", "quick"]
    depends_on:
      mlflow:
        condition: service_healthy
      ray-head:
        condition: service_healthy
      ray-worker:
        condition: service_started
    restart: "no"

volumes:
  mlflow-db:
  mlflow-artifacts:
  ray-results:
