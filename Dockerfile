# One image for every process of the virtual microgrid: plant, nodes, hub, tools.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends can-utils iproute2 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/dcmg-hil
COPY pyproject.toml README.md ./
COPY dcmg ./dcmg
COPY design ./design
COPY firmware_sim ./firmware_sim
COPY runtime ./runtime
COPY dbc ./dbc
RUN pip install --no-cache-dir .
# Gains are designed once into a shared volume; every service reads its own file.
ENTRYPOINT ["dcmg"]
CMD ["--help"]
