"""Ensembles: M drums in the same launches (warp_tumbler/ensemble.py, kernels/dem.py "Members").

The claim the design rests on: a member is the drum it would be alone. The CPU runs one lane per
sphere and sums each sphere's contacts in partner order, so a member repeats its one-drum run bit
for bit, settling included, whatever the other members do; that also shows that no contact
crosses members (their spheres fill the same space).
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import warp as wp

from warp_tumbler.config import ConfigError, load_config
from warp_tumbler.ensemble import build_ensemble, parse_sweep
from warp_tumbler.plan import plan_run
from warp_tumbler.simulation import Simulation

DURATION = 0.1  # s: spin-up (0.1 s) of test_tiny, where the bed is lifted and contacts slide
FIELDS = ("position", "velocity", "angular_velocity")


def recorded(sim: Simulation) -> list[dict]:
    snapshots = []
    sim.settle()
    sim.run(on_snapshot=lambda s: snapshots.append({k: np.array(s[k]) for k in (*FIELDS, "time", "contact_count")}))
    return snapshots


@pytest.fixture(scope="module")
def ensemble_run(device):
    base = load_config("test_tiny", {"run.duration": DURATION})
    ensemble = build_ensemble(base, members=2, sweep=[("contact.friction", (0.3, 0.5)),
                                                      ("drum.rotation_rpm", (30.0, 60.0))])
    sim = Simulation(base, device=device, ensemble=ensemble)
    return ensemble, sim, recorded(sim)


def test_members_are_the_cartesian_product_with_their_seeds(ensemble_run):
    ensemble, sim, _ = ensemble_run
    assert ensemble.count == 8 and ensemble.point_count == 4
    points = [(m.overrides["contact.friction"], m.overrides["drum.rotation_rpm"], m.seed) for m in ensemble.members]
    assert points == [(f, w, s) for f in (0.3, 0.5) for w in (30.0, 60.0) for s in (7, 8)]
    assert [m.cfg.contact.friction for m in ensemble.members] == [p[0] for p in points]
    assert sim.model.particle_count == 8 * 40 and list(sim.model.member_start) == list(range(0, 321, 40))


@pytest.mark.parametrize("member", [1, 6])
def test_a_member_repeats_its_drum_alone_bit_for_bit(ensemble_run, member, device):
    """Member 1 (seed 8, mu 0.3, 30 rpm) and 6 (seed 7, mu 0.5, 60 rpm) against the same scene run
    alone: every snapshot's positions, velocities and spins, and the settling, identical. (A GPU
    sums a sphere's contacts over lanes, whose number follows the sphere count: where the ensemble
    gets fewer lanes than the drum alone, it agrees to rounding only, and chaos grows that.)"""
    if wp.get_device(device).is_cuda:
        pytest.skip("bit for bit on the CPU (one lane per sphere); a GPU's lanes follow the sphere count")
    ensemble, sim, together = ensemble_run
    cfg = ensemble.members[member].cfg
    alone_sim = Simulation(cfg, device=device, duration=DURATION)
    assert alone_sim.plan.dt == sim.plan.dt
    alone = recorded(alone_sim)
    spheres = sim.member_spheres(member)
    assert len(alone) == len(together) > 3
    for a, b in zip(alone, together):
        assert a["time"] == b["time"]
        for name in FIELDS:
            np.testing.assert_array_equal(a[name], b[name][spheres], err_msg=f"{name} at t = {a['time']}")
        assert a["contact_count"] == b["contact_count"][member]
    assert alone_sim.fill_info.settle_time == sim.member_fill[member].settle_time
    assert alone_sim.fill_info.rms_speed == sim.member_fill[member].rms_speed


def test_members_differ_and_contacts_stay_inside_members(ensemble_run):
    """The members are different drums (a sweep that changed nothing would pass the test above),
    and every listed partner of a sphere belongs to its member."""
    ensemble, sim, together = ensemble_run
    last = together[-1]["position"]
    first, second = last[sim.member_spheres(0)], last[sim.member_spheres(2)]  # seed 7 at 30 and at 60 rpm
    assert np.abs(first - second).max() > 1e-3
    member = sim.model.particle_member.numpy()
    partner, count = sim.state.neighbour_partner.numpy(), sim.state.neighbour_count.numpy()
    listed = np.arange(partner.shape[0])[:, None] < count[None, :]
    assert listed.sum() > 0
    owner = np.broadcast_to(np.arange(partner.shape[1]), partner.shape)[listed]
    np.testing.assert_array_equal(member[partner[listed]], member[owner])


def test_a_member_that_blows_up_is_stopped_and_the_others_run_on(tmp_path, monkeypatch, capsys, device):
    """A NaN put into one sphere of member 1 after the first slot (t = 0.02 s): the run goes on to
    the end, the file records member 1's stop (what, when) and the others' snapshots stay finite."""
    from warp_tumbler.cli import main
    from warp_tumbler.stepper import DEMStepper

    original = DEMStepper.advance
    broken = []

    def break_then_advance(self, blocks=1):
        if self.state.drum_drive.numpy()[0, 0] != 0.0 and not broken and self.time() > 0.0:
            v = self.state.velocity.numpy().copy()
            v[40 + 5] = np.nan  # member 1, its sphere 5
            self.state.velocity.assign(v)
            broken.append(self.time())
        original(self, blocks)

    monkeypatch.setattr(DEMStepper, "advance", break_then_advance)
    out = tmp_path / "ensemble.h5"
    assert main(["simulate", "test_tiny", "--device", device, "--out", str(out), "--quiet", "--duration", "0.06",
                 "--members", "3"]) == 0
    err = capsys.readouterr().err
    # the NaN spreads to its contact partners within the interval: the message names the first of them
    assert "member 1 (fill.seed 8): non-finite values while running (t = 0.04 s): " in err and "sphere(s)" in err, err
    with h5py.File(out, "r") as f:
        status = [s.decode() for s in f["members/status"][()]]
        assert status[0] == status[2] == "ok" and status[1].startswith("failed: member 1 (fill.seed 8): non-finite")
        assert f["members/failed_at"][1] == pytest.approx(broken[0] + 0.02) and np.isnan(f["members/failed_at"][0])
        assert f["/"].attrs["status"] == "complete"
        position = f["snapshots/position"][()]
        start = f["members/sphere_start"][()]
        assert np.isfinite(position[:, start[0]:start[1]]).all() and np.isfinite(position[:, start[2]:]).all()


def test_every_member_stopped_stops_the_run(device):
    from warp_tumbler.errors import SimulationError

    base = load_config("test_tiny", {"run.duration": 0.04})
    sim = Simulation(base, device=device, ensemble=build_ensemble(base, members=2))
    sim.settle()
    sim.state.velocity.assign(np.full((80, 3), np.nan, np.float32))
    with pytest.raises(SimulationError, match=r"every member of the ensemble has stopped; the first, member 0 "
                                              r"\(fill.seed 7\): non-finite"):
        sim.run()


@pytest.mark.parametrize("sweep, message", [
    ([("drum.diameter", (0.06, 0.08))], r"\"drum.diameter\" cannot vary between members"),
    ([("contact.friction", (0.3, -1.0))], r"the point contact.friction = -1.0: \[contact\] friction = -1.0: must be"),
    ([("fill.seed", (1, 2))], r"members set the seeds"),
    ([("contact.friction", (0.3, 0.3))], r"repeats a value"),
    ([("contact.friction", tuple(0.01 * k for k in range(40000)))], r"80000 drums, more than 65536"),
])
def test_what_a_member_cannot_take_is_refused_naming_it(sweep, message):
    with pytest.raises(ConfigError, match=message):
        build_ensemble(load_config("test_tiny"), members=2, sweep=sweep)


def test_sweep_text_and_scene_table():
    assert parse_sweep("drum.rotation_rpm=2,5,20") == ("drum.rotation_rpm", (2.0, 5.0, 20.0))
    assert parse_sweep("particles.count=30,40") == ("particles.count", (30, 40))
    for bad in ("contact.friction", "contact.friction=", "contact.friction=0.3,x"):
        with pytest.raises(ConfigError, match="--sweep"):
            parse_sweep(bad)
    with pytest.raises(ConfigError, match="ensembles are of dry scenes"):
        build_ensemble(load_config("test_liquid_tiny"), members=2)
    assert build_ensemble(load_config("test_tiny"), members=1) is None
    cfg = load_config("test_tiny", {"ensemble.members": 3, "ensemble.sweep": {"contact.restitution": [0.5, 0.9]}})
    ensemble = build_ensemble(cfg)
    assert ensemble.count == 6 and ensemble.varied_keys == ["fill.seed", "contact.restitution"]
    with pytest.raises(ConfigError, match=r"\[ensemble\] sweep: \"contact.friction\" = \[\]: must be a non-empty"):
        load_config("test_tiny", {"ensemble.sweep": {"contact.friction": []}})


def test_an_ensemble_resumes_bit_for_bit_with_its_stopped_member(tmp_path, monkeypatch, device):
    """Three members, member 2 stopped by a NaN at t = 0.02 s, the run interrupted after 7 of 11
    snapshots (last checkpoint at slot 4) and resumed: every snapshot and checkpoint array equals the
    uninterrupted run's, and member 2 stays stopped (held in the checkpoint) without a second report."""
    from test_resume import assert_same_run, interrupt_after, scene_file

    from warp_tumbler.cli import main
    from warp_tumbler.stepper import DEMStepper

    original = DEMStepper.advance

    def break_at_first_slot(self, blocks=1):
        if self.state.drum_drive.numpy()[0, 0] != 0.0 and abs(self.time() - 0.02) < 1e-6:
            v = self.state.velocity.numpy().copy()
            v[80:] = np.nan
            self.state.velocity.assign(v)
        original(self, blocks)

    monkeypatch.setattr(DEMStepper, "advance", break_at_first_slot)
    scene = scene_file(tmp_path, "test_tiny", checkpoint_interval=0.04)
    reference, stopped = tmp_path / "reference.h5", tmp_path / "stopped.h5"
    command = ["simulate", str(scene), "--device", device, "--quiet", "--members", "3"]
    assert main([*command, "--out", str(reference)]) == 0
    interrupt_after(monkeypatch, 7)
    assert main([*command, "--out", str(stopped)]) == 130
    monkeypatch.undo()
    assert main(["simulate", "--resume", str(stopped), "--device", device, "--quiet"]) == 0
    assert_same_run(reference, stopped, exact=True)
    with h5py.File(stopped, "r") as f:
        assert [s.decode()[:6] for s in f["members/status"][()]] == ["ok", "ok", "failed"]
        assert f["members/failed_at"][2] == pytest.approx(0.04)


SPREAD_COMMAND = ["simulate", "test_tiny", "--quiet", "--duration", "0.04", "--members", "2",
                  "--sweep", "contact.friction=0.3,0.5"]


@pytest.fixture(scope="module")
def one_process_file(tmp_path_factory, device):
    """The 4-member ensemble of SPREAD_COMMAND written by one process."""
    from warp_tumbler.cli import main

    path = tmp_path_factory.mktemp("one") / "one.h5"
    assert main([*SPREAD_COMMAND, "--device", device, "--out", str(path)]) == 0
    return path


def test_members_spread_over_devices_gather_into_the_one_process_file(tmp_path, one_process_file, device):
    """simulate --devices DEV,DEV: two processes on member ranges 0:2 and 2:4, their files gathered:
    every snapshot array, /particles and /members equal the file one process writes (on the CPU
    bit for bit: the members are independent), and a part left out is refused by name."""
    from warp_tumbler.cli import main
    from warp_tumbler.gather import gather_runs
    from warp_tumbler.errors import UserError

    command, one, spread = SPREAD_COMMAND, one_process_file, tmp_path / "spread.h5"
    assert main([*command, "--devices", f"{device},{device}", "--out", str(spread)]) == 0
    assert not list(tmp_path.glob("spread.part*")) and spread.with_suffix(".xdmf").exists()
    with h5py.File(one, "r") as a, h5py.File(spread, "r") as b:
        assert b.attrs["status"] == "complete" and len(json.loads(b.attrs["gathered_from"])) == 2
        for group in ("snapshots", "particles", "members"):
            names = []
            a[group].visit(lambda n: names.append(n) if isinstance(a[group][n], h5py.Dataset) else None)
            assert names
            for name in names:
                if name != "wall_time":
                    np.testing.assert_array_equal(a[group][name][()], b[group][name][()], err_msg=f"{group}/{name}")
        assert b["scene"].attrs["member_count"] == 4 and list(b["members"].attrs["member_range"]) == [0, 4]
    part = tmp_path / "part.h5"
    assert main([*command, "--device", device, "--member-range", "0:3", "--out", str(part)]) == 0
    with pytest.raises(UserError, match=r"members 3..3 are missing"):
        gather_runs([part], tmp_path / "gathered.h5")


class FakeComm:
    """The part of mpi4py's COMM_WORLD --mpi uses, for one rank of `size` run in this process."""

    def __init__(self, rank, size, codes):
        self.rank, self.size, self.codes = rank, size, codes

    def Get_rank(self):
        return self.rank

    def Get_size(self):
        return self.size

    def Split_type(self, kind):
        return self

    def gather(self, value, root=0):
        self.codes[self.rank] = value
        return [self.codes[r] for r in range(self.size)] if self.rank == root else None


def test_mpi_ranks_run_their_parts_and_rank_0_gathers(tmp_path, one_process_file, monkeypatch, device):
    """--mpi with two ranks (run here one after the other through a stand-in for mpi4py): rank 1 runs
    members 2..3, rank 0 members 0..1 and then gathers; the file equals one process's."""
    import sys
    import types

    from warp_tumbler.cli import main

    codes = {}
    fake = types.SimpleNamespace(MPI=types.SimpleNamespace(COMM_WORLD=None, COMM_TYPE_SHARED=0))
    monkeypatch.setitem(sys.modules, "mpi4py", fake)
    out = tmp_path / "mpi.h5"
    for rank in (1, 0):
        fake.MPI.COMM_WORLD = FakeComm(rank, 2, codes)
        assert main([*SPREAD_COMMAND, "--device", device, "--mpi", "--out", str(out)]) == 0
        assert out.exists() == (rank == 0)
    with h5py.File(one_process_file, "r") as a, h5py.File(out, "r") as b:
        np.testing.assert_array_equal(a["snapshots/position"][()], b["snapshots/position"][()])
        np.testing.assert_array_equal(a["members/seed"][()], b["members/seed"][()])


def test_members_of_different_sizes_and_stiffness(device):
    """A count sweep (30 and 40 spheres) with a stiffness sweep: the members' spheres lie where
    /members says, the DEM step is the stiffest member's, and a 30-sphere member is its drum alone
    run at that step, bit for bit on the CPU."""
    base = load_config("test_tiny", {"run.duration": 0.04})
    ensemble = build_ensemble(base, sweep=[("particles.count", (30, 40)),
                                           ("contact.stiffness_normal", (2.0e4, 4.0e4))])
    sim = Simulation(base, device=device, ensemble=ensemble)
    assert list(sim.model.member_start) == [0, 30, 60, 100, 140]
    stiff = Simulation(ensemble.members[1].cfg, device=device)
    assert sim.plan.dt == stiff.plan.dt < plan_run(ensemble.members[0].cfg).dt
    together = recorded(sim)
    if wp.get_device(device).is_cuda:
        return
    alone = recorded(stiff)
    for a, b in zip(alone, together):
        np.testing.assert_array_equal(a["position"], b["position"][sim.member_spheres(1)])


def test_an_ensemble_is_not_streamed_to_rerun(tmp_path, capsys, device):
    """--rerun with an ensemble is refused before anything runs, also when the members would be
    spread over devices (whose processes do not stream)."""
    pytest.importorskip("rerun")
    from warp_tumbler.cli import main

    for extra in ([], ["--devices", f"{device},{device}"]):
        out = tmp_path / f"never{len(extra)}.h5"
        assert main(["simulate", "test_tiny", "--members", "2", "--device", device, "--out", str(out), *extra,
                     "--rerun", "save", str(tmp_path / "never.rrd")]) == 2
        assert "--rerun: not with an ensemble" in capsys.readouterr().err and not out.exists()
