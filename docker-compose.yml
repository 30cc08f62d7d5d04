# pilcod scaled out (README "Scaling out"): one PostgreSQL, one API process
# (no workers of its own) and two single-slot worker processes sharing its
# queue. On more machines, run more `pilcod worker` processes with the same
# PILCOD_DATABASE_URL.
#
#   PILCOD_API_TOKEN=$(openssl rand -hex 32) docker compose up --build
#   docker compose up --scale worker=4      # more workers
#
# The API listens on port 8080 and needs the bearer token (it is not on
# loopback inside its container). Change the database password for
# anything but a trial.
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: pilcod
      POSTGRES_PASSWORD: pilcod
      POSTGRES_DB: pilcod
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U pilcod -d pilcod"]
      interval: 2s
      timeout: 5s
      retries: 30

  api:
    build: .
    command: ["serve", "--workers", "0"]
    environment:
      PILCOD_DATABASE_URL: postgres://pilcod:pilcod@postgres:5432/pilcod
      PILCOD_API_TOKEN: ${PILCOD_API_TOKEN:?set PILCOD_API_TOKEN}
    ports:
      - "8080:8080"
    depends_on:
      postgres:
        condition: service_healthy

  worker:
    build: .
    command: ["worker", "--workers", "1"]
    environment:
      PILCOD_DATABASE_URL: postgres://pilcod:pilcod@postgres:5432/pilcod
    deploy:
      replicas: 2
    depends_on:
      postgres:
        condition: service_healthy

volumes:
  pgdata:
