# One image for every process of the virtual microgrid: plant, nodes, hub, tools.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends can-utils iproute2 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/dcmg-hil
COPY pyproject.toml README.md ./
# dcmg/ links to the floors (dcmg/design -> ../design, …); copy them all beside it.
COPY dcmg ./dcmg
COPY contract ./contract
COPY dbc ./dbc
COPY physics ./physics
COPY design ./design
COPY firmware_sim ./firmware_sim
COPY simulation ./simulation
COPY runtime ./runtime
COPY cli ./cli
RUN pip install --no-cache-dir .
# Gains are designed once into a shared volume; every service reads its own file.
ENTRYPOINT ["dcmg"]
CMD ["--help"]
