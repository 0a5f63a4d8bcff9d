# changedet with PostgreSQL. From the repository root:
#   docker compose -f docker/compose.yaml up --build
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: changedet
      POSTGRES_PASSWORD: changedet
      POSTGRES_DB: changedet
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "changedet"]
      interval: 2s
      retries: 30
  changedet:
    build: { context: .., dockerfile: docker/Dockerfile }
    depends_on:
      postgres: { condition: service_healthy }
    environment:
      CHANGEDET__STORAGE__DATABASE_URL: postgres://changedet:changedet@postgres:5432/changedet
      CHANGEDET__SERVER__ALLOW_REMOTE_WITHOUT_AUTH: "true"
    volumes: [blobs:/var/lib/changedet/blobs]
    ports: ["127.0.0.1:8080:8080", "127.0.0.1:50051:50051"]
volumes:
  pgdata:
  blobs:
