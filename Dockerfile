# One image for every process of the virtual microgrid: design, plant, nodes, hub, loggers,
# report and the rerun viewer.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends can-utils iproute2 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/dcmg-hil
COPY pyproject.toml README.md constraints.txt ./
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
# The designer (design) and the recordings and plots (viewer) too: the report and viewer
# services need them. Pinned as tested.
RUN pip install --no-cache-dir -c constraints.txt '.[all]'
# Compile every numba kernel once now (cache=True writes them beside the installed sources),
# so no container pays the compilation at start: a node is Ready in about a second.
RUN dcmg design --out /tmp/warm --quiet \
    && dcmg simulate --gains /tmp/warm --out /tmp/warm/sim > /dev/null \
    && rm -rf /tmp/warm
ENTRYPOINT ["dcmg"]
CMD ["--help"]
