# The scale-out service: API, Celery workers, PostgreSQL and RabbitMQ.
#   LOWDIM_MOCAP=/path/to/mocap docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml exec api lowdim keys create alice
# Results live on the shared volume `results`, which the API and workers both mount.
x-lowdim: &lowdim
  build:
    context: ..
    dockerfile: docker/Dockerfile
  environment:
    LOWDIM_DATABASE_URL: postgresql://lowdim:lowdim@postgres:5432/lowdim
    LOWDIM_BROKER_URL: amqp://lowdim:lowdim@rabbitmq:5672//
    LOWDIM_LEASE_SECONDS: "30"
  volumes:
    - results:/var/lib/lowdim
    - ${LOWDIM_MOCAP:?set LOWDIM_MOCAP to the motion-capture folder}:/data/mocap:ro
  depends_on:
    postgres:
      condition: service_healthy
    rabbitmq:
      condition: service_healthy

services:
  api:
    <<: *lowdim
    command: ["lowdim", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    ports:
      - "8000:8000"

  workers:
    <<: *lowdim
    command: ["lowdim", "worker", "--celery", "--processes", "2"]
    deploy:
      replicas: 2

  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: lowdim
      POSTGRES_PASSWORD: lowdim
      POSTGRES_DB: lowdim
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "lowdim"]
      interval: 5s
      retries: 10

  rabbitmq:
    image: rabbitmq:3.13
    environment:
      RABBITMQ_DEFAULT_USER: lowdim
      RABBITMQ_DEFAULT_PASS: lowdim
    healthcheck:
      test: ["CMD", "rabbitmq-diagnostics", "-q", "ping"]
      interval: 10s
      retries: 10

volumes:
  results:
  postgres:
