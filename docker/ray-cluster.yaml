# Ray cluster launcher config (AWS) for the same image: ray up docker/ray-cluster.yaml
# Build and push the image first (docker build -f docker/Dockerfile.cuda ...; docker push), then
# set docker.image below. MLflow runs on the head, bound to 127.0.0.1 (only the driver, also on
# the head, writes to it); reach the UI with
#   ray attach docker/ray-cluster.yaml --port-forward 5000      -> http://127.0.0.1:5000
# and run a sweep on the head with
#   ray exec docker/ray-cluster.yaml "cd /app && python sweeps/run.py --suite adroit \
#       --address auto --tracking-uri http://127.0.0.1:5000 --storage s3://BUCKET/ray"
# --storage must be reachable from every node (an S3 bucket here), since workers write
# checkpoints there; give the nodes an IAM role that can write it.
cluster_name: preforl
max_workers: 8
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

docker:
  image: ghcr.io/YOUR_ORG/preforl:cuda   # built from docker/Dockerfile.cuda
  container_name: preforl
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - --shm-size=8g

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    resources: {"CPU": 0}   # the head schedules and tracks; trials run on the workers
    node_config:
      InstanceType: m5.2xlarge
      ImageId: ami-0123456789abcdef0   # a Deep Learning AMI with Docker and NVIDIA drivers
  gpu-worker:
    min_workers: 0
    max_workers: 8
    resources: {}
    node_config:
      InstanceType: g5.2xlarge
      ImageId: ami-0123456789abcdef0

head_node_type: head

# The AWS node provider of the head's autoscaler needs boto3 (not a project dependency).
head_setup_commands:
  - pip install "boto3>=1.26"

head_start_ray_commands:
  - ray stop
  - >-
    nohup mlflow server --host 127.0.0.1 --port 5000
    --backend-store-uri sqlite:////data/mlflow/db/mlflow.db
    --artifacts-destination /data/mlflow/artifacts > /data/mlflow/server.log 2>&1 &
  - >-
    ray start --head --port 6379 --include-dashboard false
    --autoscaling-config ~/ray_bootstrap_config.yaml --disable-usage-stats

worker_start_ray_commands:
  - ray stop
  - ray start --address $RAY_HEAD_IP:6379 --disable-usage-stats
