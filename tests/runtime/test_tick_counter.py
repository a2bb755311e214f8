"""The plant's tick as its supervisor reads it (dcmg.runtime.tick_counter)."""

from __future__ import annotations

from dcmg.runtime.tick_counter import TickCounter, TickReader


def test_a_reader_sees_minus_one_until_the_plant_made_the_counter_then_every_tick(tmp_path):
    path = tmp_path / "plant.tick"
    reader = TickReader(path)
    assert reader.tick == -1
    counter = TickCounter(path)
    assert reader.tick == -1
    for k in (0, 1, 2, 9_999, 2**40):
        counter.set(k)
        assert reader.tick == k
    counter.close()
    reader.close()


def test_a_short_file_is_not_mapped(tmp_path):
    """A counter file cut short (being made, or hostile) reads as no tick, not a crash."""
    path = tmp_path / "plant.tick"
    path.write_bytes(b"\x01\x02")
    assert TickReader(path).tick == -1


def test_a_new_plant_replaces_the_file_and_an_old_reader_keeps_the_old_one(tmp_path):
    """The counter is renamed into place: a reader mapping the first plant's file is never
    left mapping a file truncated under it (that read would be SIGBUS)."""
    path = tmp_path / "plant.tick"
    first = TickCounter(path)
    first.set(41)
    old = TickReader(path)
    assert old.tick == 41
    second = TickCounter(path)
    second.set(7)
    assert old.tick == 41
    assert TickReader(path).tick == 7
    first.close()
    second.close()


def test_where_the_file_system_refuses_a_shared_mapping_the_counter_is_written_and_read(
    tmp_path, monkeypatch
):
    """9p (the realcan VM's shares) and some network file systems refuse mmap with EINVAL:
    the plant then writes each tick with pwrite and the launcher reads it with pread."""
    import errno

    from dcmg.runtime import tick_counter

    def refuse(*_args, **_kwargs):
        raise OSError(errno.EINVAL, "Invalid argument")

    monkeypatch.setattr(tick_counter.mmap, "mmap", refuse)
    path = tmp_path / "plant.tick"
    counter, reader = TickCounter(path), TickReader(path)
    assert reader.tick == -1
    for k in (0, 5, 123_456):
        counter.set(k)
        assert reader.tick == k
    counter.close()
    assert reader.tick == 123_456  # the last tick stays readable after the plant ends
    reader.close()
