# vloc, distributed: a gateway (REST :8000, public gRPC :50051), one service per stage (gRPC),
# Redis (shared cache, build jobs, map notifications) and a build worker, over one shared maps
# volume. docs/distributed.md explains it; tests/test_distributed_compose.py checks it. The gateway
# and the stages speak mutual TLS with certificates the one-shot `certs` service makes (vloc certs);
# REST and the public gRPC API are TLS with the gateway's certificate (clients trust certs/ca.pem).
#   docker compose up -d
#   docker compose run --rm worker vloc build /data/mydataset --name mymap --enqueue   (dataset under ./data)
x-vloc: &vloc
  image: vloc:latest
  build: {context: ., dockerfile: docker/Dockerfile}
  restart: unless-stopped
  volumes: [maps:/maps, ./data:/data:ro, certs:/certs:ro]
  environment: &vloc-env
    VLOC_MAPS_DIR: /maps
    VLOC_TLS_CA: /certs/ca.pem
    VLOC_REDIS_URL: redis://redis:6379/0
    VLOC_GRPC_HOST: 0.0.0.0
    VLOC_LOG_JSON: "true"
    VLOC_TORCH_THREADS: "2"
    OMP_NUM_THREADS: "2"
  stop_grace_period: 15s  # SIGTERM, then calls in flight finish (VLOC_GRACE_S, 10 s)
  depends_on: &vloc-depends
    redis: {condition: service_healthy}
    certs: {condition: service_completed_successfully}

services:
  certs:  # a CA and one certificate per service, made once into the certs volume
    <<: *vloc
    command: ["vloc", "certs", "/certs", "--keep"]
    restart: "no"
    volumes: [certs:/certs]
    depends_on: {}
    deploy: {resources: {limits: {cpus: "0.5", memory: 256M}}}

  redis:
    image: redis:7-alpine
    command: ["redis-server", "--save", "", "--appendonly", "yes", "--maxmemory", "512mb", "--maxmemory-policy", "volatile-lru"]
    volumes: [redis:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 2s
      retries: 10
    deploy: {resources: {limits: {cpus: "0.5", memory: 640M}}}

  descriptor:
    <<: *vloc
    environment: {<<: *vloc-env, VLOC_TLS_CERT: /certs/descriptor.pem, VLOC_TLS_KEY: /certs/descriptor.key}
    command: ["vloc", "serve", "descriptor", "--port", "50061", "--metrics-port", "9101"]
    healthcheck: &grpc-health
      test: ["CMD", "vloc", "probe", "127.0.0.1:50061"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s  # loading the model and the maps
    deploy: {resources: {limits: {cpus: "2", memory: 3G}}}

  index:
    <<: *vloc
    environment: {<<: *vloc-env, VLOC_TLS_CERT: /certs/index.pem, VLOC_TLS_KEY: /certs/index.key}
    command: ["vloc", "serve", "index", "--port", "50062", "--metrics-port", "9102"]
    healthcheck: {<<: *grpc-health, test: ["CMD", "vloc", "probe", "127.0.0.1:50062"]}
    deploy: {resources: {limits: {cpus: "1", memory: 4G}}}  # FAISS indexes live in memory

  rerank:
    <<: *vloc
    environment: {<<: *vloc-env, VLOC_TLS_CERT: /certs/rerank.pem, VLOC_TLS_KEY: /certs/rerank.key}
    command: ["vloc", "serve", "rerank", "--port", "50063", "--metrics-port", "9103"]
    healthcheck: {<<: *grpc-health, test: ["CMD", "vloc", "probe", "127.0.0.1:50063"]}
    deploy: {resources: {limits: {cpus: "2", memory: 3G}}}

  pose:
    <<: *vloc
    environment: {<<: *vloc-env, VLOC_TLS_CERT: /certs/pose.pem, VLOC_TLS_KEY: /certs/pose.key}
    command: ["vloc", "serve", "pose", "--port", "50064", "--metrics-port", "9104"]
    healthcheck: {<<: *grpc-health, test: ["CMD", "vloc", "probe", "127.0.0.1:50064"]}
    deploy: {resources: {limits: {cpus: "2", memory: 3G}}}

  gateway:
    <<: *vloc
    command: ["vloc", "serve", "gateway", "--host", "0.0.0.0", "--port", "8000", "--grpc-port", "50051",
              "--descriptor", "descriptor:50061", "--index", "index:50062",
              "--rerank", "rerank:50063", "--pose", "pose:50064"]
    ports: ["8000:8000", "50051:50051"]
    # API keys on (README "Keys and limits"): docker compose exec gateway vloc keys create --name app
    volumes: [maps:/maps, ./data:/data:ro, certs:/certs:ro, keys:/keys]
    environment:
      <<: *vloc-env
      VLOC_TLS_CERT: /certs/gateway.pem
      VLOC_TLS_KEY: /certs/gateway.key
      VLOC_AUTH: required
      VLOC_KEYS_FILE: /keys/keys.json
    healthcheck: {<<: *grpc-health, test: ["CMD", "vloc", "probe", "https://127.0.0.1:8000/readyz"], start_period: 20s}
    depends_on:
      <<: *vloc-depends
      descriptor: {condition: service_healthy}
      index: {condition: service_healthy}
      # re-rank and pose are not waited for: while they start, answers degrade to retrieval
      rerank: {condition: service_started}
      pose: {condition: service_started}
    deploy: {resources: {limits: {cpus: "1", memory: 1G}}}

  worker:
    <<: *vloc
    environment: {<<: *vloc-env, VLOC_TLS_CERT: /certs/worker.pem, VLOC_TLS_KEY: /certs/worker.key}
    command: ["vloc", "worker"]
    deploy: {resources: {limits: {cpus: "2", memory: 4G}}}

volumes:
  certs: {}
  maps: {}
  redis: {}
  keys: {}
