# A multi-station lab's database. The daemon service joins this file with the daemon issue;
# until then this only provides the PostgreSQL that stations can point storage.url at:
#   MOCAPBENCH_STORAGE__URL=postgresql+psycopg://mocapbench:mocapbench@localhost:5432/mocapbench
services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: mocapbench
      POSTGRES_PASSWORD: mocapbench
      POSTGRES_DB: mocapbench
    ports:
      - "127.0.0.1:5432:5432"
    volumes:
      - mocapbench-db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mocapbench"]
      interval: 5s
      retries: 10

volumes:
  mocapbench-db:
