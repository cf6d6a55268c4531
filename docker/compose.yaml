# A shared "cloud brain": PostgreSQL, a one-off migration job, and two service replicas behind it.
# Untested here (no Docker engine on the development machine); commands match the `pickbrain` CLI.
services:
  db:
    image: postgres:15
    environment:
      POSTGRES_PASSWORD: pickbrain
      POSTGRES_DB: pickbrain
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U postgres -d pickbrain"]
      interval: 2s
      retries: 30

  migrate:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["pickbrain", "db", "upgrade"]
    environment: &env
      DATABASE_URL: postgresql+psycopg://postgres:pickbrain@db:5432/pickbrain
      PICKBRAIN_API_KEYS: ${PICKBRAIN_API_KEYS:?set e.g. "robot:rk-...,admin:ak-..."}
    depends_on:
      db: {condition: service_healthy}

  seed:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["pickbrain", "experiences", "import", "models/experiences.json"]
    environment: *env
    depends_on:
      migrate: {condition: service_completed_successfully}

  api:
    build: {context: .., dockerfile: docker/Dockerfile}
    environment: *env
    deploy: {replicas: 2}
    ports: ["8000-8001:8000"]
    depends_on:
      seed: {condition: service_completed_successfully}

volumes:
  pgdata:
