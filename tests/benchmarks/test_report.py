"""The benchmark report's own arithmetic (its figures live in docs/)."""

from __future__ import annotations

from benchmarks.report import cpu_ticks, flying_s, stolen

# /proc/stat's first line as Linux writes it (proc(5)): user nice system idle
# iowait irq softirq steal guest guest_nice, in clock ticks.
STAT_A = "cpu  1000 0 200 5000 0 0 100 700 0 0\ncpu0 500 0 100 2500 0 0 50 350 0 0\n"
STAT_B = "cpu  1600 0 300 5200 0 0 100 1800 40 0\ncpu0 800 0 150 2600 0 0 50 900 20 0\n"


def test_steal_is_its_share_of_all_ticks_between_two_readings():
    a, b = cpu_ticks(STAT_A), cpu_ticks(STAT_B)
    assert a == (700, 7000)
    # Guest time (40) is part of user time already and is not added again.
    assert b == (1800, 9000)
    # (1800 - 700) / (9000 - 7000) = 55 %.
    assert stolen(a, b) == ", 55 % of the CPU time stolen by the hypervisor"


def test_no_steal_figure_without_two_readings_or_time_between_them():
    a = cpu_ticks(STAT_A)
    assert stolen(None, a) == ""
    assert stolen(a, a) == ""
    # A kernel without the steal column (before Linux 2.6.11) steals nothing.
    assert cpu_ticks("cpu  1 2 3 4 5 6 7\n") == (0, 28)


def test_this_machine_reads_its_own_ticks():
    a = cpu_ticks()
    assert a is not None and a[1] > 0 and 0 <= a[0] <= a[1]


def test_flying_time_from_either_form_of_sitl_json():
    assert flying_s({"flying_wall_s": 12.5, "sim_time_s": 100.0, "sim_to_wall": 7.0}) == 12.5
    # A tree older than the field: 100 simulated s at 4x real time is 25 s flying.
    assert flying_s({"sim_time_s": 100.0, "sim_to_wall": 4.0}) == 25.0
