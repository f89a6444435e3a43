"""A runtime monitor: notices when the plant leaves the abstraction it was verified on.

At every option's end it compares what the physics measured with the abstraction table's
statistics for that leg (and inspection) and robot type: energy, risk and duration as
standardised residuals ``z = (measured - mean) / sd`` (``sd`` the table's spread, floored, see
:class:`MonitorConfig`), success against the leg's success probability (a leg fails when
the robot stalls or runs out of the option's time).

**A robot lost to its battery or its dose is an alarm at once.** An option cut short by an
empty battery or the damage dose (:data:`ROBOT_LOSSES`) says nothing about its leg's cost (it
did not finish, and the calibration leaves such options out of its success probabilities), so
it feeds neither the cost nor the leg-failure statistic. It is evidence about the robot: the
verified allocation keeps every robot at or above the map's battery minimum, and its risk far
below the damage dose, with probability at least 95 % per episode, and the routes it lets a
robot drive (its mask, with the shield where the allocation requires one) stay above the
minimum on the table's bounds. A robot that empties its battery or takes the damage dose is
outside what was verified for it, so the option raises a ``success`` alarm by itself (verdict
``lost``), and the adaptation takes the robot out of the table, as for a robot whose options
keep failing. A change so large that it cuts every option of a robot short (a pack at a few per
cent of its capacity, a leak of thousands of Gy/h on its path) is then caught at its first
option, where the cost statistics, which only read options that finished, would never see it.

**The test: a CUSUM of likelihood ratios per robot and quantity, with the episode's shared
draw in its model.** The options of one episode share the mission's draws (each source's
strength, the robot's rolling resistance and pack: :mod:`amarl_sim.models.noise`), so a robot's
residuals in one episode move together: ``z_i = u + e_i``, ``u`` the episode's shared part
(variance ``rho``), ``e_i`` the option's own (variance ``1 - rho``), ``u`` drawn afresh each
episode. A test that takes them as independent adds the shared part up over an episode's
options: a strong mission (a Map B Scutum episode whose risk residuals averaged 2.3) then
passes any threshold tuned for independent noise, and with correlated residuals nothing but the
shared share says how far an episode's mean may wander. So the statistic is the log-likelihood
ratio of a shift ``delta`` (:attr:`MonitorConfig.shift`) in the mean of the residuals from the
episode's first option on, under that equicorrelated normal model: after ``n`` options of an
episode whose clipped residuals sum to ``T``,

    L_n = delta (T - n delta / 2) / (1 - rho + n rho)

(the generalised least-squares form of ``sum z_i`` against the episode's covariance). With
``rho = 0`` it is the textbook CUSUM increment ``delta (z - delta / 2)``; with ``rho > 0`` an
episode's evidence levels off at ``delta (mean - delta / 2) / rho``, however many options it
has, because its options measure one draw ``u`` more than they measure a changed plant. Across
episodes (independent draws) the evidence adds up as in Page's CUSUM: the statistic is
``S_{e-1} + L_n`` with ``S_e = max(0, S_{e-1} + L_end)``, and an alarm when it is over ``h``.
So a plant that changed between episodes (every scenario here does: the change holds from an
episode on) is found within that episode when it is large, and over several when it is small.
Why CUSUM: the change comes at an unknown episode of a long run, and the CUSUM is the SPRT
restarted at every change point (Lorden: the least worst-case delay for a given false-alarm
rate). Why per robot (beside the per-leg test below): a source or a worn pack changes many
legs a little each, and a leg is met only a few times per episode; pooling a robot's legs lets
two or three options detect a change. The legs to adapt are found after the alarm: those of the robot whose
residuals since the change point (the first option of the episode after which ``S`` was last
0, CUSUM's estimate of it) average above ``flag_z``.

**The settings.** ``rho = 0.3``: above every shared share measured, in the calibration's
held-out missions (0.03 to 0.20 of the residuals' variance, per map, robot and quantity) and in
the learners' unchanged runs (0.15 to 0.28; benchmarks/monitor_false_alarms.py reports both).
``delta = 3`` standard deviations, the least shift to find within an episode (the scenarios
here move the changed robot's residuals by 3 to 30). ``z_clip = 5`` and ``h = 14``: one
residual, however large (a robot held up in traffic beside a source on one leg), adds at most
``delta z_clip - delta^2 / 2 = 10.5`` and never raises an alarm; two at the start of an episode
raise it when they average above 4.5 (``L_2 = 3 (T - 3) / 1.3``), three above 4.0, four above
3.7, and however many, an episode whose residuals average below 2.9 never does. (An option at a
patrol point gives two residuals per quantity, its leg's and its inspection's.) Under the model
each look is safe by 5.3 standard deviations of ``T`` or more (``L_n > h`` means ``T`` above
``(h D + delta^2 n / 2) / delta``, against its spread ``sqrt(n D)``, ``D = 1 - rho + n rho``):
about 6e-8 each, so at most 2e-6 per episode of 25 options (a union bound). Residuals are
neither normal nor exactly equicorrelated, so the rate that matters is the one measured on
unchanged noisy runs (docs/runtime_assurance.md).
Duration is recorded but does not alarm (traffic makes its tail heavy, and no available
scenario changes it). The success test, a Bernoulli CUSUM of the log-likelihood ratio of a
failure rate ``p1`` against the leg's ``p0 = 1 - success_prob`` with ``p1 = 0.5``, ``h = 6``:
one failure raises ``S`` by ``log(p1 / p0)``, every success lowers it by about 0.69.
On a leg the calibration never saw fail (``p0`` at its floor ``1e-3``: 6.2) one failure raises
the alarm; on a leg that failed in some of its calibration samples (a stall in traffic; ``p0``
1/60 or more: at most 3.4) it takes two or three close together. One failure suffices there
because leg failures are that rare in the learners' plant: none in 497,903 options of the
paper's unchanged grid (Maps C, A, B, AMARL and AMARL-shield), so the single-failure alarm adds
no false alarm there, and a robot whose drive fails is noticed at its first option.

**Beside it, a two-sided CUSUM per leg, under a family-wise false-alarm rate.** Pooling a
robot's legs hides a change on a few of them: a source moved toward one patrol point raises
the legs beside it by 10 to 60 spreads while the rest fall a little, and the robot's mean
hardly moves. So every entry (leg or inspection), robot and quantity (energy, risk) has its own
statistic, one per side (a rise, a fall), updated once per episode with the mean ``Y`` of that
entry's residuals in the episode (clipped at ``+z_clip`` for the rise, ``-z_clip`` for the fall):

    S+_e = max(0, S+_{e-1} + delta (Y - b - delta / 2) / v),   S-_e likewise with -Y,

``v`` the variance an episode's mean residual of one leg may have when nothing changed, and
``b`` a tolerance (:attr:`MonitorConfig.leg_tolerance`, 1 spread): what "nothing changed" means
for one leg is that its mean is within ``b`` spreads of the table's, not exactly the table's.
The learners' routes meet traffic where the calibration's random routes did not: in Map C's
unchanged runs one robot's risk on depot->p2 averaged 1.6 to 1.9 spreads over the table's in
every seed (the largest of 1,124 entries; 4 % were above 1), and with ``b = 0`` that bias alone
raised an alarm after 20 episodes of an unchanged run (the rest of a robot's legs, pooled,
never notice it). With ``b = 1`` such a leg drifts down, ``delta (1.9 - 2.5)`` an episode. The
options of an episode that meet one leg share its draw (a source's strength, the floor) far
more than a robot's options share, so no share below 1 is assumed: an episode's mean is one
observation, whose variance is at most a residual's, 1 by the table's calibration, or the
held-out missions' variance of a residual where that is larger
(:attr:`MonitorConfig.leg_variance`, raised by the calibration's ``residual_shares``' ``var``).
Under that bound, and a mean within ``b``, ``exp`` of each increment has mean at most 1, so
``exp(S)`` from any start is a non-negative supermartingale and by Ville's inequality passes
``e^h`` with probability at most ``e^{-h}``; a CUSUM restarts once per episode, so a stream
raises a false alarm within ``E`` episodes with probability at most ``E e^{-h}``. The
threshold follows from the stated rate: **Bonferroni** over the ``K`` streams of the table
(robots x their type's entries x 2 quantities x 2 sides),

    h_leg = ln(K E / alpha),

``alpha`` the family-wise false-alarm rate per run of ``E`` episodes
(:attr:`MonitorConfig.leg_alpha`, :attr:`MonitorConfig.leg_horizon`: 0.05 per run of 200,
the target's 1 in 20). Bonferroni rather than a max-statistic threshold: the max over ``K``
streams needs their joint distribution when nothing changed, which a hundred held-out missions
cannot give at a rate of 1 in 20 runs, while Bonferroni holds whatever the legs share (they do:
a source, the floor), and costs little, the threshold growing with ``ln K`` (13.6 for Map C's
192 streams, 15.2 for Map B's 960). A change of ``c`` spreads on one leg adds ``delta (c - b - delta / 2)``
per episode that meets it (1.5 for 3 spreads, 4.5 for 4, at most 7.5 clipped): an alarm within
about nine episodes that meet it for 3 spreads, three for 4, two for a large one, however the
robot's other legs move. A rise alarms
like the robot's test (``Alarm.leg`` names the entry, which is the one flagged); a fall
(``Alarm.direction`` ``"below"``) is recorded, and adapts nothing, the table being then
conservative there.

*The legs' thresholds, weighted by the verified routes.* A robot masked to its allocation
drives only the legs between its points and the depot, and inspects only its points (no robot
drove any other entry in the 180 masked runs that benchmarks/monitor_replay.py replays), so
most of the table's streams are never updated, yet each took its share of ``alpha``. Told the
routes (``Monitor(routes=...)``: each robot's ``points`` in the allocation, renewed at every
re-synthesis), the rate is split before any data: :attr:`MonitorConfig.route_share` (0.9) of
``alpha`` over the ``K_r`` streams on the routes, the rest over all ``K`` (weighted Bonferroni,
which holds whichever streams the robots do update): ``h_leg = ln(K_r E / (0.9 alpha))`` on a
route (:attr:`Monitor.leg_h`), ``ln(K E / (0.1 alpha))`` off it (``leg_h_off``). On Map B's
allocation that is 13.5 (160 streams) and 17.5, on Map C's 12.6 and 15.9: two clipped meetings
of a leg (15.0) alarm where Map B needed three, one (7.5) never does. Map B's moved source,
whose first alarm is a leg's, then alarms after 9 options on the changed legs instead of 18
(replayed, benchmarks/results/monitor_replay.md). Without routes (the RL runs) every entry
has ``ln(K E / alpha)`` as before.

**Beside them, the drive legs: each robot's, and the fleet's energy.** What a mission draws
moves a robot's drive legs together and its inspections hardly at all. In the paper's unchanged
runs (Maps C, A, B) one robot's drive-leg energy residuals share 0.43 to 0.88 of their variance
within an episode (its rolling resistance and its pack are drawn once per mission), their risk
0.08 to 0.83 (the sources' strengths), its inspections 0.00 to 0.15 (benchmarks/results/
monitor_replay.md); pooled, 0.12 to 0.28, what the robot's test's ``rho`` bounds. So a
change of the floor, a motor or a localisation that makes a robot drive further raises its
drive legs and none of its inspections, and neither test above sees it soon: in the robot's
test the inspections are half of the residuals, a 3-spread rise of the legs averages about
1.3 there and lowers the statistic (below ``delta / 2``); each leg's test, met once or twice
an episode, gains ``delta (c - b - delta / 2)`` = 1.5 to 3 an episode from a 3.5- to
4-spread rise, against ``h_leg`` = 15.2 on Map B, 13.5 on its routes (options on the changed
legs to the alarm, Map B's floor 48 and motor loss 58, benchmarks/results/runtime_affected.md). So each robot and
quantity has a third CUSUM, over its drive legs alone: the robot's equicorrelated
likelihood ratio with the drive legs' share ``rho_g`` (:attr:`MonitorConfig.group_shared`, 0.9:
above every share measured) and the leg tests' ``v``,

    L_n = delta (T - n delta / 2) / (v (1 - rho_g + n rho_g)),

which levels off at ``delta (mean - delta / 2) / (v rho_g)`` an episode: an episode of a
robot's drive legs is one observation of its draw more than it is ``n`` of the plant. And the
fleet's energy: the robots draw their rolling resistance and pack independently, so the
log-likelihood ratio of the same shift in every robot's drive-leg energy is the sum of theirs
(its ``exp`` a product of independent martingales under the model), and a floor that raises
every robot's legs adds every robot's evidence in each episode. (Risk is not pooled across
robots: the sources' strengths are drawn once for the fleet.) A robot's drive legs count in the
fleet's sum from its second of the episode on (the product martingale with each robot's first
observation revealed with its second), so one residual per robot, however large (traffic),
does not raise it, as one residual never raises a robot's drive-leg test: its ``L_1`` is at
most ``delta (z_clip - delta / 2)`` = 10.5 (``v`` >= 1), below ``h_g`` for any fleet (10.6 for
one robot). The thresholds, as for the legs: under the model each stream passes ``h_g``
within ``E`` episodes with probability at most ``E e^{-h_g}``, so Bonferroni over its ``K_g = 2 R + 1`` streams (``R`` robots; no fleet stream
for one) gives ``h_g = ln(K_g E / alpha_g)`` with ``alpha_g`` =
:attr:`MonitorConfig.group_alpha` = 0.01 per run of ``E`` = 200 episodes (11.5 on Map C, 11.9 on
Map B); the monitor's family-wise rate under the model is then at most the sum of its
families', 0.05 + 0.01, the drive legs' tails' 0.01 (below) and the robot's tests' (about
1e-3). A robot's drive-leg alarm is that
robot's (``Alarm.leg`` empty: its energy adapts as a type of its own, its risk scales the
flagged legs); a fleet's is the robot's with the most evidence since the change point, and at
the episode's end each other robot whose drive legs since the change point rose (the one-sided
z-test of the mean of its episodes' means, variance ``v (rho_g + (1 - rho_g) / n_e)`` per
episode, at ``share_alpha`` Bonferroni over them) gets one shared from it. Both take as evidence
every drive leg of the robot from the change point to the episode's end (the re-synthesis
comes after it; the few legs before the alarm share one draw and say little of the change's
size). After an alarm the group, the fleet's and its robots' are quiet for the rest of the
episode: its options share the draw the alarm was raised on. Replayed over the runtime
benchmark's unmonitored runs (benchmarks/results/monitor_replay.md), the median options on the
changed legs to the alarm: Map B floor 48 to 9, drift 14 to 8, motor loss 58 to 36; Map C floor
20 to 7, wheel wear 9 to 6; no other family slower, and no alarm in the unchanged records.
Map C's floor adapts both robots at the first alarm in every seed, Map B's all three in 2 of
5 and two in the others: one episode of a robot whose drive legs rose 2.5 spreads is not told
from its draw at ``share_alpha`` under this model, and that robot is left to its own tests.

**The drive legs' energy, with the calibration's mission factors.** ``rho_g`` bounds every
robot's draw by the most the table's spreads let a residual have, and that bound is what
limits the drive legs' test: in the learners' unchanged runs of Map B an episode's mean
drive-leg energy residual has a variance of 0.29 to 0.40 for a Runner (per robot and run),
0.60 to 0.87 for the Scutum, and a motor that
raises one Runner's legs about 3 spreads gains at most ``delta (3 - delta / 2) / 0.9 = 5`` an
episode against ``h_g`` = 11.9 (three episodes, 36 options on the changed legs). What differs
between the two types is not in the residuals but in the plant: a robot's drive energy over a
mission is its legs' means times one draw (its rolling resistance, its pack), and the team
calibration measures that draw's size, per type, in its held-out missions: the spread ``s`` of
a robot's measured energy over the sum of its options' means (the report's
``mission_factors``: 3.9 % for Map B's Runners, 5.5 % for its Scutum; :func:`mission_spreads`).
A relative draw ``u`` of spread ``s`` moves a leg of mean ``m`` and (floored) spread ``sd`` by
``u m / sd`` of its spreads, so the leg *loads* ``a = min(sqrt v, s m / sd)`` on it, and two
legs of one episode share ``a_1 a_2``; a leg's own part is at most ``v - a^2``. The mean of an
episode's ``n`` drive-leg residuals then has, when nothing changed, the variance

    V = (sum a / n)^2 + sum (v - a^2) / n^2,

and the drive legs' test of energy is the likelihood ratio of a shift ``delta`` in that mean,
``L_n = delta (T / n - delta / 2) / V`` (``V`` from the legs met so far; with one leg ``V = v``,
so one residual still adds at most 10.5), in each robot's and the fleet's stream, at the same
``h_g``. A Scutum's legs, whose means are large against their spreads, load near 1 (``V`` about
0.8); a Runner's about 0.5 (``V`` about 0.4): the variance each robot's draw has, from the
calibration, not a bound for every robot. Measured in the paper's unchanged runs (Maps C, A,
B, 60 runs of 200 episodes), the episode means over ``sqrt V`` have a spread of 0.78 to 1.00
per robot and run, a mean of -0.44 to 0.27, and reach at most 3.3
(benchmarks/results/monitor_replay.md).
``MonitorConfig(mission_loadings=False)``, a monitor given no spreads (a solo calibration's
table), and risk (the sources' strengths, drawn once for the fleet, are not one draw per
robot) keep ``v (rho_g + (1 - rho_g) / n)``.

**Beside them, the drive legs' tails: a count of residuals far out.** Some changes raise a
robot's drive legs in bursts rather than on average. A localisation drift of 0.3 m makes some
passages through a door a detour (z of 5 to 13) and leaves the next pass of the same leg as the
table says (z about 0); a Scutum whose motors lost torque pays on some legs far more than on
others. Every test above then climbs and falls back: the leg's, whose meetings are clipped at
``z_clip``, loses on the quiet pass what it gained on the detour; the drive legs', which pools
all of a robot's drive legs, is diluted by the legs the change does not touch (on Map E, the
facility plant, the drift's median was 16 options on the affected legs to the alarm and the
Scutum's motor loss 11, against the target's 10; docs/runtime_assurance.md). What does not fall
back is how *often* the residuals lie far out: in the committed Map E records after the change
20 to 26 % of the drifted Runner's drive legs have an energy residual above 4, 27 to 42 % of
the Scutum's, against about 1 in 1,000 when nothing changed. So each robot has a tail count of
its drive legs' energy (:mod:`amarl_sim.runtime.tails`): a Bernoulli CUSUM of the indicator
``x = [z > c]``, ``c`` = :attr:`MonitorConfig.tail_level`, the log-likelihood ratio of a tail
frequency ``p1`` against ``p0``,

    llr(x) = x ln(p1 / p0) + (1 - x) ln((1 - p1) / (1 - p0)),

summed from an episode's start and carried across episodes like the drive legs' test
(``S_e = max(0, S_{e-1} + the episode's sum)``; an alarm when the running sum passes ``h_t``).
Where every drive leg's chance of passing ``c`` is at most ``p0`` given the run so far, ``exp``
of each increment has mean at most 1 (``p p1 / p0 + (1 - p) (1 - p1) / (1 - p0)`` rises with
``p`` and is 1 at ``p0``), so from any episode's start ``exp(S)`` is a non-negative
supermartingale, passes ``e^{h_t}`` with probability at most ``e^{-h_t}`` (Ville), and a stream,
restarted at most once per episode, raises a false alarm within ``E`` episodes with probability
at most ``E e^{-h_t}``. Bonferroni over the ``K_t = R`` streams (one per robot: energy only,
below) gives ``h_t = ln(K_t E / alpha_t)``, ``alpha_t`` = :attr:`MonitorConfig.tail_alpha` =
0.01 per run of ``E`` = 200 episodes, its own share of the monitor's rate: 10.6 on Map C (2
robots), 11.0 on Map B (3), 11.7 on Map E (6).

*The settings*, each chosen once for every map. ``c = 4``: above it an unchanged plant's
drive-leg energy residuals are rare and come alone, while the target's smallest change (3
spreads on a leg) puts 16 % of that leg's residuals above it (of unit spread), 4 spreads half,
and a detour's z of 5 to 13 all. Measured in the learners' unchanged records, residuals above 4:
Map C 6 of 84,000 drive legs, A 0 of 84,038, B 9 of 54,688 (its Scutum 0 of 14,000), Map E's
200-episode claim runs 22 of 131,515 (a Scutum's 2.7e-4, 95 % upper bound 4.3e-4), Map E's
runtime runs while unchanged (its 5 unchanged runs, and each seed's 15 episodes before the
change, which the families share) 9 of 14,977 drive legs (a Scutum's 9.1e-4, the largest rate of
any map and type), and never more than two in one robot's episode. Above 3 they are several
times more frequent (Map E's Scutums' ten times) and come in clusters of up to five in one
robot's episode, one mission's draw (a Scutum's rolling resistance) moving its legs together,
which the count's model does not allow for. ``p0`` = 0.01 (:data:`TAIL_P0`), a stated floor
rather than a calibrated bound: the team calibration's report carries its held-out missions'
residual variances and shares (``residual_shares``, :func:`mission_spreads`) but no tail counts,
and the held-out missions' own tails, on random routes that meet traffic the verified routes do
not, are heavier than the learners' (above 4: 0.29 % of a Runner's drive legs on Map C, 0.47 to
0.85 % on A, B and E, a Scutum's 0.97 % on B and 1.25 % on E; 95 % upper bounds up to 2.0 %).
0.01 is eight times the largest rate in the learners' records and at or above every Runner's
held-out rate. With ``p0`` at the held-out Scutums' upper bound, 0.02, the count is too slow for
the drift (a median of 13 options on its affected legs, replayed), so a bound from the
calibration's missions would not meet the target; were the true rate 0.0125 (the Scutums'
held-out rate), ``p0`` = 0.01 would raise a false alarm in about 0.3 % of a stream's runs
(simulated, ten drive legs an episode). ``p1`` = 0.2: the tail frequency of the target's
smallest change, 3 spreads on every leg (16 %), and below what the bursts give (above). So a
residual above 4 adds ``ln(20)`` = 3.0 and one at or below it takes 0.21 away: four alarm with
at most six quiet drive legs among them on Map C, at most one on Map E, five within fifteen on
Map E; an unchanged plant, whose residuals pass 4 about once per thousand drive legs and no more
than twice in one episode, stays far below (benchmarks/results/monitor_replay_tail.md has the
largest statistic). Risk has no tail count: counted the same way over the same records, the risk
residuals found the drift after 65 to 88 of the Runner's drive legs and the motor loss never
(the energy residuals: after 14 to 17 and 7 to 25), so a risk count would add streams, and raise
``h_t``, for nothing; a source's change moves a robot's risk on every leg near it, which the
tests above see.

An alarm of the count is its robot's drive-leg alarm, built as the drive legs' test builds one
(``Alarm.leg`` empty, the evidence every drive leg of the robot since the change point, at the
episode's end), so the adaptation reads it unchanged; every other robot is asked whether its
drive legs rose too, as the fleet's alarm asks, since the fleet's test is then quiet for the
rest of the episode, as are the robot's drive-leg tests (and its count after theirs). The count
may alarm before the drive legs' tests do, on the robot whose drive legs passed the level first:
on a table without mission spreads, a fleet-wide change's other robots are then adapted with it
only where their drive legs rose at ``share_alpha`` (19 of 20 seeds of the synthetic floor in
tests/test_monitor_properties.py; the one left, its draw of the episode low, alarms an episode
later). Replayed over Map E's unmonitored runs
(benchmarks/results/monitor_replay_tail.md), the median options on the affected legs to the
alarm: the drift 16 to 6 (per seed 6, 7, 5, 5, 8), the Scutum's motor loss 11 to 7 (11, 5, 6, 7,
12), the wheel wear 6 to 6 (4, 4, 6, 6, 8, from 6, 6, 6, 6, 8), every other family as before,
and the same robots adapted at the first alarm; no new alarm in the unchanged records (the paper
grid's 60 runs, Map E's 12 claim runs, the 45 runs' episodes before their change), whose largest
tail statistic was 5.1 against ``h_t`` = 11.7. ``MonitorConfig(tail_test=False)`` is the monitor
without it, record for record.

**A change that shows in several robots is the fleet's.** A floor, every pack, a source: such a
change moves every robot that drives there, but the robots' tests pass their thresholds at
different options (or one never does before the table is adapted, and a robot left on the old
table is verified on numbers it no longer meets). So at every rise alarm (the robot's test or
a leg's) each other robot's residuals of that quantity since the alarm's change point (on the
same leg, for a leg's alarm) are asked whether they rose too: a one-sided z-test of their mean
(the mean of its episodes' means, whose variance when nothing changed is at most
``v (rho + (1 - rho) / n_e)`` summed over the window's episodes over their number squared,
the robot's test's equicorrelated model; on one leg ``rho = 1``, as in the leg's own test:
in the learners' unchanged runs of Maps B and C, a leg met twice or more an episode shares a
median of 0.63 to 0.98 of its variance there, per robot and quantity) at level :attr:`MonitorConfig.share_alpha`, Bonferroni
over the other robots. A robot that passes gets an alarm of its own at the same option, with
its evidence since the change point (``Alarm.shared_from`` names the robot that raised it, and
the first alarm's ``shared_with`` every robot it showed in), so the adaptation changes every
affected robot's entries in the same re-synthesis; a change in one robot stays that robot's.
Before that, a leg's alarm is widened to its robot where the same test (at level
``share_alpha``) finds the robot's other entries rose too: a floor or a pack moves every leg a
little, and its first alarm is often one leg's; the robot's alarm then adapts all of them (its
energy: a type of its own), and the other robots are asked about all their legs.

A drive-leg alarm of energy under the loaded model (a robot's as well as the fleet's) asks
the other robots' drive legs, under the same model, at the episode's end: a floor raises every
robot's drive legs and none of its inspections, which the question above averages in (on Map
B a Scutum whose legs rose 2.5 spreads was not told from its draw that way). And where the
change shows in one other robot or more (that robot passes the test, or its own test alarmed
in the episode), it is the fleet's: every other robot that drove since the change point is
given the alarm too, with its own evidence, in the same re-synthesis. A robot the change
barely reached in that episode (its mission's draw low) is then adapted with the others rather
than left verified on figures it may no longer meet until its own test alarms; one it did not
reach loses little, since an energy alarm scales a robot's entries by its own median ratio
since the change point, at least 1. A change in one robot stays that robot's: nothing shows
elsewhere.

Alongside, each robot's running totals in an episode are compared with what its verified mask
allows (``mask_risk``, ``mask_energy_pct``): a total beyond it is recorded (``over-route``) but is
the shield's business, not an alarm.

Pure: no engine imports; it reads option records (``options.csv``'s fields).
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import Any

from amarl_sim.abstraction import DEPOT
from amarl_sim.abstraction.residuals import (
    ABS_SD_FLOOR,
    REL_SD_FLOOR,
    Residual,
    entry_name,
    option_residuals,
)
from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.abstraction.team import LEG_FAILURES
from amarl_sim.runtime.tails import TailStream, tail_increments, tail_threshold

MONITOR_FIELDS = [
    "episode", "option", "robot", "robot_type", "leg", "quantity", "measured", "table_mean",
    "table_ucb", "z", "statistic", "threshold", "verdict",
]

#: The quantities that raise alarms (duration is recorded only).
ALARMING = ("energy_pct", "risk", "success")

#: Option outcomes that end a robot's mission by its own state, not its leg's: each raises a
#: ``success`` alarm at once (see the module docstring).
ROBOT_LOSSES = ("battery empty", "damaged by radiation")

#: The quantities the drive legs' tail count runs on (module docstring, "the drive legs' tails").
TAIL_QUANTITIES = ("energy_pct",)

#: ``p0`` of the tail count: a floor on the frequency of drive-leg energy residuals above
#: ``tail_level`` when nothing changed (module docstring, "the drive legs' tails").
TAIL_P0 = 0.01


@dataclass(frozen=True)
class MonitorConfig:
    """The sequential test's settings (see the module docstring).

    Args:
        shift: the shift of the residuals' mean the energy and risk test looks for
            (``delta``), in standard deviations.
        shared: the share of a residual's variance that one episode's options share
            (``rho``, the mission's draws).
        h: threshold of the energy and risk statistic.
        z_clip: largest residual one leg or inspection contributes.
        rel_sd_floor: least spread, as a fraction of the mean (a leg whose samples hardly vary).
        abs_sd_floor: least spread per quantity, in its unit (% energy, risk, s).
        p1: the failure rate the success test looks for.
        h_success: its threshold.
        min_failure_p: least failure probability assumed for a leg (p0).
        flag_z: least mean residual since the change point for a leg to be adapted.
        leg_tests: whether the per-leg two-sided CUSUMs run beside the robot's test.
        leg_tolerance: how far a leg's mean may sit from the table's, in spreads, and still be
            "unchanged" (``b``).
        leg_alpha: their family-wise false-alarm rate per run of ``leg_horizon`` episodes.
        route_share: the share of ``leg_alpha`` given to the entries of the robots' verified
            routes, where the monitor is told them (the rest to every other entry).
        leg_horizon: the episodes of a run that rate holds over.
        leg_variance: least variance of one episode's mean residual of a leg when nothing
            changed (``v``; raised per robot and quantity by the held-out missions' ``var``).
        share_alpha: level of the test that a rise alarm's change shows in another robot.
        history_episodes: how many past episodes of each robot's residuals that test reads.
        group_tests: whether the drive legs' tests (each robot's, and the fleet's energy) run
            beside the others.
        group_shared: the share of a drive-leg residual's variance that one episode's drive
            legs of a robot share (``rho_g``).
        group_alpha: their family-wise false-alarm rate per run of ``leg_horizon`` episodes.
        mission_loadings: whether the drive legs' energy model takes the size of a robot's
            shared draw from the calibration's mission factors, each leg loading on it by its
            mean over its spread, where the monitor is given them (``Monitor(mission_spreads=
            ...)``; module docstring, "The drive legs' energy, with the calibration's mission
            factors"); else (and for risk) ``group_shared`` bounds it.
        tail_test: whether each robot's drive legs' energy has a tail count beside the other
            tests (module docstring, "Beside them, the drive legs' tails").
        tail_level: the residual ``z`` above which a drive leg counts as in the tail (``c``).
        tail_p0: the tail frequency assumed at most when nothing changed (``p0``).
        tail_p1: the tail frequency the test looks for (``p1``).
        tail_alpha: its family-wise false-alarm rate per run of ``leg_horizon`` episodes.
    """

    shift: float = 3.0
    shared: float = 0.3
    h: float = 14.0
    z_clip: float = 5.0
    rel_sd_floor: float = REL_SD_FLOOR
    abs_sd_floor: Mapping[str, float] = field(default_factory=lambda: dict(ABS_SD_FLOOR))
    p1: float = 0.5
    h_success: float = 6.0
    min_failure_p: float = 1e-3
    flag_z: float = 2.0
    leg_tests: bool = True
    leg_tolerance: float = 1.0
    leg_alpha: float = 0.05
    route_share: float = 0.9
    leg_horizon: int = 200
    leg_variance: float = 1.0
    share_alpha: float = 0.01
    history_episodes: int = 20
    group_tests: bool = True
    group_shared: float = 0.9
    group_alpha: float = 0.01
    mission_loadings: bool = True
    tail_test: bool = True
    tail_level: float = 4.0
    tail_p0: float = TAIL_P0
    tail_p1: float = 0.2
    tail_alpha: float = 0.01

    def __post_init__(self) -> None:
        if self.shift <= 0 or self.h <= 0 or self.z_clip <= 0:
            raise ValueError("MonitorConfig: shift, h and z_clip must be > 0")
        if not 0.0 <= self.shared < 1.0:
            raise ValueError(f"MonitorConfig: shared must be in [0, 1), not {self.shared}")
        if not 0.0 < self.leg_alpha < 1.0:
            raise ValueError(f"MonitorConfig: leg_alpha must be in (0, 1), not {self.leg_alpha}")
        if not 0.0 < self.route_share < 1.0:
            raise ValueError(
                f"MonitorConfig: route_share must be in (0, 1), not {self.route_share}")
        if self.leg_horizon < 1 or self.leg_variance <= 0:
            raise ValueError("MonitorConfig: leg_horizon must be >= 1 and leg_variance > 0")
        if not 0.0 <= self.group_shared < 1.0:
            raise ValueError(
                f"MonitorConfig: group_shared must be in [0, 1), not {self.group_shared}")
        if not 0.0 < self.group_alpha < 1.0:
            raise ValueError(
                f"MonitorConfig: group_alpha must be in (0, 1), not {self.group_alpha}")
        if not 0.0 < self.tail_p0 < self.tail_p1 < 1.0:
            raise ValueError(f"MonitorConfig: need 0 < tail_p0 < tail_p1 < 1, not tail_p0 = "
                             f"{self.tail_p0}, tail_p1 = {self.tail_p1}")
        if not 0.0 < self.tail_alpha < 1.0:
            raise ValueError(
                f"MonitorConfig: tail_alpha must be in (0, 1), not {self.tail_alpha}")

    def leg_threshold(self, streams: int, share: float = 1.0) -> float:
        """``h_leg = ln(K E / (share alpha))`` for ``K`` = ``streams`` (module docstring)."""
        return math.log(max(1, streams) * self.leg_horizon / (share * self.leg_alpha))

    def group_threshold(self, streams: int) -> float:
        """``h_g = ln(K_g E / alpha_g)`` for ``K_g`` = ``streams`` (see the module docstring)."""
        return math.log(max(1, streams) * self.leg_horizon / self.group_alpha)

    def tail_threshold(self, streams: int) -> float:
        """``h_t = ln(K_t E / alpha_t)`` for ``K_t`` = ``streams`` (see the module docstring)."""
        return tail_threshold(streams, self.leg_horizon, self.tail_alpha)


@dataclass
class Alarm:
    """A raised alarm: which robot and quantity, when, and the evidence since the change point.

    Args:
        episode: episode of the option that raised it.
        option: the run's option counter at that option.
        robot: the robot whose stream alarmed.
        quantity: ``energy_pct``, ``risk`` or ``success``.
        since_option: the estimated change point (first option after ``S`` was last 0).
        evidence: entry key -> measured / mean ratios since the change point (energy, risk),
            or the failures since it (success).
    """

    episode: int
    option: int
    robot: str
    quantity: str
    since_option: int
    evidence: dict[str, list[float]]
    flagged: list[str] = field(default_factory=list)
    lost: str = ""  # the robot was lost on that option: "battery empty", "damaged by radiation"
    leg: str = ""  # a leg's test raised it: the entry (``runner:p1->p2``), else the robot's
    direction: str = "above"  # ``below``: a leg's cost fell (recorded, adapts nothing)
    shared_with: list[str] = field(default_factory=list)  # robots the change shows in as well
    shared_from: str = ""  # raised because the change of this robot's alarm shows here too

    def describe(self) -> dict[str, Any]:
        out = {"episode": self.episode, "option": self.option, "robot": self.robot,
               "quantity": self.quantity, "since_option": self.since_option,
               "flagged": list(self.flagged)}
        if self.lost:
            out["lost"] = self.lost
        if self.leg:
            out["leg"] = self.leg
        if self.direction != "above":
            out["direction"] = self.direction
        if self.shared_with:
            out["shared_with"] = list(self.shared_with)
        if self.shared_from:
            out["shared_from"] = self.shared_from
        return out


@dataclass
class _Stream:
    statistic: float = 0.0
    since: int = 0  # option after which the statistic was last 0
    # entry -> [(option, z, ratio)] since the change point
    samples: dict[str, list[tuple[int, float, float]]] = field(default_factory=dict)
    # Energy and risk: the evidence carried from earlier episodes, and this episode's options
    # and sum of clipped residuals so far (since the episode began or the last alarm).
    carry: float = 0.0
    n: int = 0
    total: float = 0.0
    episode: int | None = None

    def restart(self, option: int) -> None:
        """No evidence of a change up to ``option`` (the change point is after it)."""
        self.statistic = self.carry = self.total = 0.0
        self.n, self.since, self.samples = 0, option, {}

    def begin_episode(self, episode: int, option: int) -> None:
        """A new episode's first option is ``option + 1``: its shared draw is a new one, so the
        evidence so far is carried as it stands (or dropped, if it is none)."""
        self.episode = episode
        carry = max(0.0, self.statistic)
        if carry == 0.0:
            self.restart(option)
        self.carry, self.n, self.total = carry, 0, 0.0


@dataclass
class _Side:
    """One side (a rise or a fall) of a leg's CUSUM."""

    statistic: float = 0.0
    since: int = 0  # option after which the statistic was last 0
    samples: list[tuple[int, float, float]] = field(default_factory=list)  # (option, z, ratio)


@dataclass
class _Member:
    """One robot's part of a drive-leg group: this episode's drive legs and their clipped
    residuals' sum, their loadings' sum and their own variances' sum (``Monitor.
    _group_variance``), and its log-likelihood ratio carried from earlier episodes since the
    group's change point."""

    n: int = 0
    total: float = 0.0
    carry: float = 0.0
    load: float = 0.0
    own: float = 0.0


@dataclass
class _Group:
    """The equicorrelated CUSUM of the drive legs of one robot, or of every robot at once (the
    fleet's): the robots' log-likelihood ratios added (their draws are independent)."""

    statistic: float = 0.0
    carry: float = 0.0
    since: int = 0  # option after which the statistic was last 0
    episode: int | None = None
    members: dict[str, _Member] = field(default_factory=dict)
    quiet: int | None = None  # the episode of its last alarm: its draw is not looked at again

    def restart(self, option: int) -> None:
        self.statistic = self.carry = 0.0
        self.since, self.members = option, {}

    def begin_episode(self, episode: int, option: int,
                      llr: Callable[[str, _Member], float]) -> None:
        """A new episode (its first option ``option + 1``): each member's evidence of the last
        one is carried, or all of it dropped where the sum is none."""
        self.episode = episode
        carry = max(0.0, self.statistic)
        if carry == 0.0:
            self.restart(option)
            return
        self.carry = carry
        for rid, m in self.members.items():
            m.carry += llr(rid, m)
            m.n, m.total, m.load, m.own = 0, 0.0, 0.0, 0.0


class Monitor:
    """Per robot and quantity CUSUM over the options of a run, per leg a two-sided one, over
    each robot's drive legs and the fleet's, and a count of each robot's drive legs far out in
    the tail (see the module docstring).

    Args:
        table: the abstraction table in use (replaced by :meth:`rebase` after re-synthesis).
        allowed: robot -> {"risk": .., "energy_pct": ..}, what its verified mask allows per
            episode (``None``: not checked).
        config: the test's settings.
        out: ``monitor.csv`` to append to (``None``: keep nothing).
        residual_shares: the calibration report's held-out ``residual_shares`` (robot ->
            quantity -> {"var": ..}): a leg's ``v`` is at least their ``var`` (``None``: the
            config's ``leg_variance`` alone).
        routes: robot -> the points its verified allocation sends it to (``allocation.json``'s
            ``points``): the legs' thresholds weigh the entries among them and the depot
            (``None``: every entry alike; module docstring, "the verified routes").
        mission_spreads: robot type -> the spread (standard deviation) of a robot's measured
            energy over the sum of its options' means in the calibration's held-out missions
            (:func:`mission_spreads` of the calibration report): the size of the shared draw
            in the drive legs' energy model (``None``: ``group_shared`` bounds it; module
            docstring, "The drive legs' energy, with the calibration's mission factors").
    """

    def __init__(self, table: AbstractionTable, allowed: Mapping[str, Mapping[str, float]] | None,
                 config: MonitorConfig | None = None, out: Path | None = None,
                 residual_shares: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None,
                 routes: Mapping[str, Iterable[str]] | None = None,
                 mission_spreads: Mapping[str, float] | None = None) -> None:
        self.table = table
        #: robot -> its type's mission spread, kept by robot: an adapted table gives a robot
        #: a type of its own, whose draw is the robot's as before.
        self.spreads = {rid: float(mission_spreads[t]) for rid, t in table.robots
                        if mission_spreads and t in mission_spreads}
        #: (robot, entry) -> its drive leg's loading on the shared draw, as last met.
        self._loads: dict[tuple[str, str], float] = {}
        self.routes = _route_nodes(routes)
        self.allowed = dict(allowed or {})
        self.cfg = config or MonitorConfig()
        self.streams: dict[tuple[str, str], _Stream] = {}
        #: (robot, quantity, entry) -> its rise and its fall.
        self.leg_streams: dict[tuple[str, str, str], tuple[_Side, _Side]] = {}
        self._variance = {(rid, q): float(v["var"]) for rid, qs in (residual_shares or {}).items()
                          for q, v in qs.items() if v.get("var") is not None}
        self._set_leg_thresholds()
        self.leg_largest = 0.0  # the largest leg statistic reached (either side)
        #: (robot, quantity) or ("fleet", "energy_pct") -> its drive legs' CUSUM.
        self.groups: dict[tuple[str, str], _Group] = {}
        #: This episode's drive-leg alarms, and the robots to ask at its end whether the
        #: change shows in them too (a fleet's alarm).
        self._group_alarms: list[tuple[Alarm, list[str]]] = []
        self.group_h = self.cfg.group_threshold(self.group_stream_count())
        self.group_largest = 0.0  # the largest drive-leg statistic reached
        #: (robot, quantity) -> its drive legs' tail count.
        self.tails: dict[tuple[str, str], TailStream] = {}
        self.tail_h = self.cfg.tail_threshold(self.tail_stream_count())
        self.tail_largest = 0.0  # the largest tail statistic reached
        self._parts: dict[tuple[str, str, str], list[tuple[int, float, float]]] = {}
        #: (robot, quantity) -> its residuals of the last episodes: (episode, option, entry,
        #: z, ratio), what the fleet's test reads.
        self.history: dict[tuple[str, str], list[tuple[int, int, str, float, float]]] = {}
        self.option = 0
        self.alarms: list[Alarm] = []
        self.over_route = 0
        self._file = self._writer = None
        if out is not None:
            new = not out.exists()
            self._file = out.open("a", newline="")
            self._writer = csv.DictWriter(self._file, MONITOR_FIELDS)
            if new:
                self._writer.writeheader()

    # -- residuals ---------------------------------------------------------------------------

    def residuals(self, rtype: str, o: Mapping[str, Any]) -> list[Residual]:
        """(entry key, quantity, measured, table mean, per-option bound, z) of each part of one
        successful option (its leg, its inspection) and quantity, with this test's floors
        (:func:`amarl_sim.abstraction.residuals.option_residuals`)."""
        return option_residuals(self.table, rtype, o, self.cfg.rel_sd_floor,
                                self.cfg.abs_sd_floor)

    def leg_stream_count(self) -> int:
        """``K``: the table's robots x their type's entries x 2 quantities x 2 sides."""
        per_type = defaultdict(int)
        for key in (*self.table.legs, *self.table.dwell):
            per_type[key[0]] += 1
        return sum(4 * per_type[t] for _, t in self.table.robots)

    def on_route(self, robot: str, entry: str) -> bool:
        """Whether an entry (``runner:p1->p2``, ``runner:@p1``) is on the robot's verified
        route: a leg between two of its points or the depot, an inspection of one of them
        (every entry, where the monitor was told no routes)."""
        if self.routes is None:
            return True
        nodes = self.routes.get(robot, frozenset())
        where = entry.partition(":")[2]
        if where.startswith("@"):
            return where[1:] in nodes
        origin, _, target = where.partition("->")
        return origin in nodes and target in nodes

    def route_stream_count(self) -> int:
        """``K_r``: the streams of the entries on the robots' verified routes (x 2 quantities
        x 2 sides)."""
        return sum(4 for rid, t in self.table.robots for key in (*self.table.legs,
                                                                 *self.table.dwell)
                   if key[0] == t and self.on_route(rid, entry_name(key)))

    def _set_leg_thresholds(self) -> None:
        """``leg_h`` on the verified routes, ``leg_h_off`` elsewhere: Bonferroni weighted by
        ``route_share`` (one threshold over every entry where no routes are known)."""
        k = self.leg_stream_count()
        if self.routes is None:
            self.leg_h = self.leg_h_off = self.cfg.leg_threshold(k)
            return
        share = self.cfg.route_share
        self.leg_h = self.cfg.leg_threshold(self.route_stream_count(), share)
        self.leg_h_off = self.cfg.leg_threshold(k, 1.0 - share)

    def group_stream_count(self) -> int:
        """``K_g``: the table's robots x 2 quantities, and the fleet's energy with two robots
        or more."""
        robots = len(self.table.robots)
        return 2 * robots + (1 if robots > 1 else 0)

    def tail_stream_count(self) -> int:
        """``K_t``: the table's robots x the quantities the tail count runs on."""
        return len(self.table.robots) * len(TAIL_QUANTITIES)

    def leg_variance(self, robot: str, quantity: str) -> float:
        """``v`` of the robot's and quantity's leg tests (see the module docstring)."""
        return max(self.cfg.leg_variance, self._variance.get((robot, quantity), 0.0))

    def _stream(self, robot: str, quantity: str) -> _Stream:
        key = (robot, quantity)
        if key not in self.streams:
            self.streams[key] = _Stream(since=self.option)
        return self.streams[key]

    # -- the test ----------------------------------------------------------------------------

    def observe_episode(self, episode: int, report: Mapping[str, Any]) -> list[Alarm]:
        """Every option of one finished episode, in the order they ended; returns the alarms
        raised (at most one per robot and quantity)."""
        options = sorted(
            ((float(o["start_time_s"]) + float(o["duration_s"]), rid, o)
             for rid, r in report["robots"].items() for o in r["options"]),
            key=lambda t: (t[0], t[1]),
        )
        raised: list[Alarm] = []
        self._parts = {}
        keep = episode - self.cfg.history_episodes
        for k, rows in self.history.items():
            self.history[k] = [r for r in rows if r[0] > keep]
        totals = {rid: {"risk": 0.0, "energy_pct": 0.0} for rid in report["robots"]}
        for _, rid, o in options:
            o = o if isinstance(o, Mapping) else vars(o)
            self.option += 1
            rtype = report["robots"][rid]["type"]
            if rid not in self.table.robot_ids:
                continue  # a robot taken out of the table (lost): nothing to compare
            rtype = self.table.robot_type(rid)
            raised += self._observe_success(episode, rid, rtype, o)
            if o["success"]:
                raised += self._observe_costs(episode, rid, rtype, o)
            for q in totals[rid]:
                totals[rid][q] += float(o[q])
                cap = self.allowed.get(rid, {}).get(q)
                if cap is not None and totals[rid][q] > cap:
                    self.over_route += 1
                    self._row(episode, rid, rtype, "(episode total)", q, totals[rid][q], cap,
                              None, None, None, None, "over-route")
                    self.allowed[rid] = {**self.allowed[rid], q: math.inf}  # once per episode
        if self.cfg.leg_tests:
            raised += self._observe_legs(episode)
        raised += self._complete_groups(episode)
        raised += self._shared(episode, raised)
        self.alarms += raised
        if self._file is not None:
            self._file.flush()
        return raised

    def _observe_success(
        self, episode: int, rid: str, rtype: str, o: Mapping[str, Any]
    ) -> list[Alarm]:
        cfg = self.cfg
        leg = self.table.legs.get((rtype, o["origin"], o["target"]))
        p0 = max(cfg.min_failure_p, 1.0 - (leg.success_prob if leg is not None else 1.0))
        ok = bool(int(o["success"]))
        leg_name = f"{o['origin']}->{o['target']}"
        if not ok and o.get("reason") in ROBOT_LOSSES:
            # The robot is lost to its own state: outside what was verified for it, whatever
            # the leg (which says nothing about its cost or its failure rate).
            s = self._stream(rid, "success")
            self._row(episode, rid, rtype, leg_name, "success", 0, 1 - p0, None, None,
                      s.statistic, cfg.h_success, "lost")
            s.samples = {leg_name: [(self.option, 0.0, 0.0)]}
            s.since = self.option - 1
            return [self._raise(episode, rid, "success", s, lost=str(o["reason"]))]
        if not ok and o.get("reason") not in LEG_FAILURES:
            # Ended for a reason that is neither the leg's nor the robot's (none the plant
            # gives today): no evidence either way.
            self._row(episode, rid, rtype, leg_name, "success", 0, 1 - p0, None, None,
                      self._stream(rid, "success").statistic, cfg.h_success, "cut short")
            return []
        llr = math.log((1 - cfg.p1) / (1 - p0)) if ok else math.log(cfg.p1 / p0)
        s = self._stream(rid, "success")
        s.statistic = max(0.0, s.statistic + llr)
        if s.statistic == 0.0:
            s.since, s.samples = self.option, {}
        elif not ok:
            s.samples.setdefault(f"{o['origin']}->{o['target']}", []).append(
                (self.option, 0.0, 0.0)
            )
        verdict = "alarm" if s.statistic > cfg.h_success else ("failed" if not ok else "ok")
        self._row(episode, rid, rtype, f"{o['origin']}->{o['target']}", "success", int(ok),
                  1 - p0, None, None, s.statistic, cfg.h_success, verdict)
        if verdict != "alarm":
            return []
        return [self._raise(episode, rid, "success", s)]

    def _observe_costs(
        self, episode: int, rid: str, rtype: str, o: Mapping[str, Any]
    ) -> list[Alarm]:
        cfg = self.cfg
        raised = []
        for key, q, measured, mean, ucb, z in self.residuals(rtype, o):
            name = entry_name(key)
            if q not in ALARMING:
                self._row(episode, rid, rtype, name, q, measured, mean, ucb, z, None, None,
                          "recorded")
                continue
            s = self._stream(rid, q)
            if s.episode != episode:
                s.begin_episode(episode, self.option - 1)
            s.n += 1
            s.total += min(z, cfg.z_clip)
            d, rho = cfg.shift, cfg.shared
            s.statistic = s.carry + d * (s.total - s.n * d / 2) / (1 - rho + s.n * rho)
            ratio = measured / mean if mean > 0 else math.inf
            s.samples.setdefault(name, []).append((self.option, z, ratio))
            self._parts.setdefault((rid, q, name), []).append((self.option, z, ratio))
            self.history.setdefault((rid, q), []).append((episode, self.option, name, z, ratio))
            alarm = s.statistic > cfg.h
            verdict = "alarm" if alarm else ("above-ucb" if ucb is not None and measured > ucb
                                             else "ok")
            self._row(episode, rid, rtype, name, q, measured, mean, ucb, z, s.statistic, cfg.h,
                      verdict)
            if alarm:
                raised.append(self._raise(episode, rid, q, s))
            if cfg.group_tests and len(key) == 3:
                load = self._loading(rid, q, key, mean)
                if load is not None:
                    self._loads[(rid, name)] = load
                raised += self._observe_group(episode, rid, q, z, load)
            if cfg.tail_test and len(key) == 3 and q in TAIL_QUANTITIES:
                raised += self._observe_tail(episode, rid, q, z)
        return raised

    def _loaded(self, rid: str, q: str) -> bool:
        """Whether the robot's drive legs of ``q`` are modelled with the mission spread."""
        return q == "energy_pct" and self.cfg.mission_loadings and rid in self.spreads

    def _loading(self, rid: str, q: str, key: tuple, mean: float) -> float | None:
        """A drive leg's loading on its robot's shared draw: ``min(1, s m / sd)``, ``s`` the
        mission spread, ``m`` and ``sd`` the leg's mean and (floored) spread (``None`` where
        the robot's drive legs of ``q`` are not so modelled)."""
        if not self._loaded(rid, q):
            return None
        entry = self.table.legs.get(key)
        std = entry.energy_pct_std if entry is not None else 0.0
        sd = max(std, self.cfg.rel_sd_floor * abs(mean), self.cfg.abs_sd_floor["energy_pct"])
        return min(math.sqrt(self.leg_variance(rid, q)), self.spreads[rid] * abs(mean) / sd)

    def _group_variance(self, rid: str, q: str, n: int, load: float, own: float) -> float:
        """The variance, when nothing changed, of the mean of ``n`` clipped drive-leg residuals
        of one episode: ``v ((sum a / n)^2 + sum (1 - a^2) / n^2)`` with the legs' loadings
        ``a`` (``load`` their sum, ``own`` the sum of ``1 - a^2``), or
        ``v (rho_g + (1 - rho_g) / n)`` where the robot's are not loaded (module docstring)."""
        v = self.leg_variance(rid, q)
        if self._loaded(rid, q):
            return (load / n) ** 2 + own / n**2
        rho = self.cfg.group_shared
        return v * (rho + (1 - rho) / n)

    def _group_llr(self, rid: str, q: str, m: _Member) -> float:
        """A member's log-likelihood ratio of this episode's drive legs so far: a shift
        ``delta`` of their mean, whose variance is :meth:`_group_variance` (module docstring,
        "Drive legs")."""
        if m.n == 0:
            return 0.0
        d = self.cfg.shift
        return d * (m.total / m.n - d / 2) / self._group_variance(rid, q, m.n, m.load, m.own)

    def _member_llr(self, key: tuple[str, str], rid: str, m: _Member) -> float:
        """A robot's part of a group's statistic. In the fleet's a robot's drive legs count
        from its second of the episode on: its first alone is one residual, and one per robot
        must not raise the fleet's test, as one never raises a robot's."""
        if key[0] == "fleet" and m.n < 2:
            return 0.0
        return self._group_llr(rid, key[1], m)

    def _observe_group(self, episode: int, rid: str, q: str, z: float,
                       load: float | None = None) -> list[Alarm]:
        """One drive-leg residual (its loading ``load``, where loaded) into its robot's group,
        and (energy) into the fleet's."""
        raised: list[Alarm] = []
        keys = [(rid, q)] + ([("fleet", q)] if q == "energy_pct" and len(self.table.robots) > 1
                             else [])
        for key in keys:
            g = self.groups.setdefault(key, _Group(since=self.option - 1))
            if g.quiet == episode:
                continue
            if g.episode != episode:
                g.begin_episode(episode, self.option - 1,
                                lambda r, mm, key=key: self._member_llr(key, r, mm))
            m = g.members.setdefault(rid, _Member())
            m.n += 1
            m.total += min(z, self.cfg.z_clip)
            if load is not None:
                m.load += load
                m.own += self.leg_variance(rid, q) - load * load
            g.statistic = g.carry + sum(self._member_llr(key, r, mm)
                                        for r, mm in g.members.items())
            self.group_largest = max(self.group_largest, g.statistic)
            if g.statistic > self.group_h:
                raised += self._raise_group(episode, key, g)
        return raised

    def _raise_group(self, episode: int, key: tuple[str, str], g: _Group) -> list[Alarm]:
        """A drive-leg group's alarm: its robot's, or (the fleet's) that of the robot with the
        most evidence since the group's change point; which other robots' drive legs rose too
        is asked at the episode's end (:meth:`_complete_groups`)."""
        q = key[1]
        _, rid = max((m.carry + self._group_llr(r, q, m), r) for r, m in g.members.items())
        alarm = Alarm(episode, self.option, rid, q, g.since + 1, {}, [])
        # A fleet's alarm, and a robot's of energy where the loaded model runs, ask every
        # other robot's drive legs whether they rose too (a floor moves every robot's legs
        # and none of its inspections, which the robot's test's question would average in).
        # Every robot that drove since the change point is asked (:meth:`_complete_groups`
        # skips one that did not), not only the fleet stream's members: a robot whose first
        # option of the episode ends after the alarm is no member yet.
        if key[0] == "fleet" or self._loaded(rid, q):
            others = [r for r, _ in self.table.robots if r != rid]
        else:
            others = []
        self._group_alarms.append((alarm, others))
        rtype = "" if key[0] == "fleet" else self.table.robot_type(key[0])
        self._row(episode, key[0], rtype, "(drive legs)", q, None, None, None, None,
                  g.statistic, self.group_h, "group-alarm")
        members = list(g.members)
        g.restart(self.option)
        # The rest of the episode shares the draw it alarmed on; and the fleet's test, or its
        # robots', would alarm again on the same evidence before the re-synthesis.
        for k in [key, ("fleet", q), *((r, q) for r in members)]:
            if k in self.groups:
                self.groups[k].quiet = episode
            if k in self.tails:
                self.tails[k].quiet = episode
        return [alarm]

    def _observe_tail(self, episode: int, rid: str, q: str, z: float) -> list[Alarm]:
        """One drive-leg residual into its robot's tail count; past ``h_t``, the robot's
        drive-leg alarm (module docstring, "the drive legs' tails")."""
        cfg = self.cfg
        t = self.tails.setdefault((rid, q), TailStream(since=self.option - 1))
        mine = self.groups.get((rid, q))
        if t.quiet == episode or (mine is not None and mine.quiet == episode):
            return []  # a drive-leg alarm of this robot's in this episode: its draw is spent
        stat = t.observe(episode, self.option, z > cfg.tail_level,
                         tail_increments(cfg.tail_p0, cfg.tail_p1))
        self.tail_largest = max(self.tail_largest, stat)
        if stat <= self.tail_h:
            return []
        alarm = Alarm(episode, self.option, rid, q, t.since + 1, {}, [])
        # Every other robot is asked whether its drive legs rose too, as the fleet's alarm
        # asks: the fleet's test, quiet for the rest of the episode, would have.
        self._group_alarms.append((alarm, [r for r, _ in self.table.robots if r != rid]))
        self._row(episode, rid, self.table.robot_type(rid), "(drive legs)", q, None, None, None,
                  z, stat, self.tail_h, "tail-alarm")
        t.restart(self.option)
        t.quiet = episode
        for k in ((rid, q), ("fleet", q)):
            if k in self.groups:
                self.groups[k].quiet = episode
        return [alarm]

    def _drive_rows(self, rid: str, q: str, since: int) -> list[tuple[int, int, str, float, float]]:
        """The robot's drive-leg residuals of ``q`` from option ``since`` on."""
        return [r for r in self.history.get((rid, q), []) if r[1] >= since and "->" in r[2]]

    def _complete_groups(self, episode: int) -> list[Alarm]:
        """At an episode's end (the re-synthesis comes after it), each drive-leg alarm's
        evidence is every drive leg of its robot from the change point to there (one
        episode's drive legs share its draw, so the few before the alarm say little more of the
        change's size than its first), and a fleet's alarm (or a robot's of energy, under the
        loaded model) is given to each other robot whose drive legs since the change point
        rose: the one-sided z-test of the mean of its episodes' means under the drive legs'
        model, at ``share_alpha``, Bonferroni over them. Where it shows in one other robot or
        more, the change is the fleet's, and every other robot that drove since the change
        point is given it too (module docstring, "A change that shows in several robots").
        A robot with a drive-leg alarm of its own in the episode is given none. Returns the
        alarms given."""
        cfg = self.cfg
        out: list[Alarm] = []
        own = {(a.robot, a.quantity) for a, _ in self._group_alarms}
        given: set[tuple[str, str]] = set()
        for alarm, others in self._group_alarms:
            q = alarm.quantity
            self._set_evidence(alarm, self._drive_rows(alarm.robot, q, alarm.since_option))
            bound = NormalDist().inv_cdf(1.0 - cfg.share_alpha / max(1, len(others)))
            rose, rest = [], []
            # Its own test alarmed there, or an earlier alarm of the episode gave it the change.
            shows = any((rid, q) in own or (rid, q) in given for rid in others)
            for rid in others:
                rows = self._drive_rows(rid, q, alarm.since_option)
                if (rid not in self.table.robot_ids or not rows or (rid, q) in own
                        or (rid, q) in given):
                    continue
                (rose if self._drive_rose(rid, q, rows, bound) else rest).append((rid, rows))
            if (rose or shows) and self._loaded(alarm.robot, q):
                rose += rest  # the fleet's: each robot adapted by its own evidence (>= 1)
            for rid, rows in rose:
                shared = Alarm(episode, alarm.option, rid, q, alarm.since_option,
                               {}, [], shared_from=alarm.robot)
                self._set_evidence(shared, rows)
                alarm.shared_with.append(rid)
                given.add((rid, q))
                out.append(shared)
        self._group_alarms = []
        return out

    def _drive_rose(self, rid: str, q: str, rows: list[tuple[int, int, str, float, float]],
                    bound: float) -> bool:
        """Whether a robot's drive legs' residuals ``rows`` rose: the mean of its episodes'
        means over ``bound`` times its standard deviation under the drive legs' model."""
        v = self.leg_variance(rid, q)
        by_episode: dict[int, list[tuple[float, float]]] = defaultdict(list)
        for ep, _, name, z, _ in rows:
            by_episode[ep].append((min(z, self.cfg.z_clip), self._loads.get((rid, name), 0.0)))
        m = len(by_episode)
        mean = sum(sum(z for z, _ in za) / len(za) for za in by_episode.values()) / m
        var = sum(self._group_variance(rid, q, len(za), sum(a for _, a in za),
                                       sum(v - a * a for _, a in za))
                  for za in by_episode.values()) / m**2
        return mean > bound * math.sqrt(var)

    def _set_evidence(self, alarm: Alarm, rows: list[tuple[int, int, str, float, float]]) -> None:
        """An alarm's evidence (entry -> ratios) and flagged entries from residual rows."""
        names: dict[str, list[tuple[float, float]]] = defaultdict(list)
        for _, _, name, z, ratio in rows:
            names[name].append((z, ratio))
        alarm.evidence = {n: [r for _, r in zr] for n, zr in names.items()}
        alarm.flagged = sorted(n for n, zr in names.items()
                               if sum(z for z, _ in zr) / len(zr) > self.cfg.flag_z)

    def _observe_legs(self, episode: int) -> list[Alarm]:
        """Each entry met in the episode: its two sides updated with the episode's mean."""
        cfg, d = self.cfg, self.cfg.shift
        raised = []
        for (rid, q, name), rows in self._parts.items():
            if rid not in self.table.robot_ids:
                continue  # taken out of the table by an alarm of this episode's
            first, last = rows[0][0], rows[-1][0]
            sides = self.leg_streams.setdefault((rid, q, name), (_Side(since=first - 1),
                                                                 _Side(since=first - 1)))
            v = self.leg_variance(rid, q)
            for sign, side, direction in ((1.0, sides[0], "above"), (-1.0, sides[1], "below")):
                y = sum(min(sign * z, cfg.z_clip) for _, z, _ in rows) / len(rows)
                if side.statistic == 0.0:
                    side.since, side.samples = first - 1, []
                side.statistic = max(0.0, side.statistic
                                     + d * (y - cfg.leg_tolerance - d / 2) / v)
                if side.statistic == 0.0:
                    side.since, side.samples = last, []
                    continue
                side.samples += rows
                self.leg_largest = max(self.leg_largest, side.statistic)
                h = self.leg_h if self.on_route(rid, name) else self.leg_h_off
                if side.statistic <= h:
                    continue
                rtype = self.table.robot_type(rid)
                self._row(episode, rid, rtype, name, q, None, None, None, sign * y,
                          side.statistic, h, f"leg-{direction}")
                raised.append(Alarm(
                    episode, last, rid, q, side.since + 1,
                    {name: [r for _, _, r in side.samples]}, [name], leg=name,
                    direction=direction))
                side.statistic, side.since, side.samples = 0.0, last, []
        self._parts = {}
        return raised

    def _rose(self, rid: str, q: str, since: int, leg: str, bound: float,
              skip: str = "") -> list[tuple[int, int, str, float, float]] | None:
        """The robot's residuals of ``q`` from option ``since`` on (on ``leg`` only, written
        without its type, or every entry but ``skip``), where their mean passes the one-sided
        z-test at ``bound`` (module docstring, "A change that shows in several robots");
        ``None`` where it does not."""
        cfg = self.cfg
        rows = [r for r in self.history.get((rid, q), []) if r[1] >= since and r[2] != skip
                and (not leg or r[2].partition(":")[2] == leg)]
        by_episode: dict[int, list[float]] = defaultdict(list)
        for ep, _, _, z, _ in rows:
            by_episode[ep].append(min(z, cfg.z_clip))
        if not by_episode:
            return None
        m = len(by_episode)
        mean = sum(sum(zs) / len(zs) for zs in by_episode.values()) / m
        # One leg's options of an episode share its draw: its mean is one observation, as in
        # the leg's own test (module docstring, "A change that shows in several robots").
        rho = 1.0 if leg else cfg.shared
        var = self.leg_variance(rid, q) * sum(
            rho + (1 - rho) / len(zs) for zs in by_episode.values()) / m**2
        return rows if mean > bound * math.sqrt(var) else None

    def _alarm_of(self, episode: int, alarm: Alarm, rid: str, leg: str,
                  rows: list[tuple[int, int, str, float, float]]) -> Alarm:
        """An alarm of ``rid`` with its evidence ``rows`` (a leg's, or every entry's)."""
        names: dict[str, list[tuple[float, float]]] = defaultdict(list)
        for _, _, name, z, ratio in rows:
            names[name].append((z, ratio))
        flagged = sorted(n for n, zr in names.items()
                         if sum(z for z, _ in zr) / len(zr) > self.cfg.flag_z)
        mine = next(iter(names)) if leg else ""
        return Alarm(episode, alarm.option, rid, alarm.quantity, alarm.since_option,
                     {n: [r for _, r in zr] for n, zr in names.items()},
                     [mine] if leg else flagged, leg=mine, shared_from=alarm.robot)

    def _shared(self, episode: int, raised: list[Alarm]) -> list[Alarm]:
        """Where a rise alarm's change shows beyond it: over the robot's other legs (a leg's
        alarm widened to the robot), and in each other robot (module docstring, "A change
        that shows in several robots")."""
        cfg = self.cfg
        robots = list(self.table.robot_ids)
        others = max(1, len(robots) - 1)
        bound = NormalDist().inv_cdf(1.0 - cfg.share_alpha / others)
        have = {(a.robot, a.quantity, a.leg.partition(":")[2]) for a in raised}
        out: list[Alarm] = []
        for alarm in [a for a in raised if a.quantity in ("energy_pct", "risk")
                      and a.direction == "above" and a.robot in robots]:
            leg = alarm.leg.partition(":")[2]
            if leg and (alarm.robot, alarm.quantity, "") not in have:
                rows = self._rose(alarm.robot, alarm.quantity, alarm.since_option, "",
                                  NormalDist().inv_cdf(1.0 - cfg.share_alpha), skip=alarm.leg)
                if rows is not None:  # the robot's other legs rose too: the robot's change
                    mine = self.history[(alarm.robot, alarm.quantity)]
                    out.append(self._alarm_of(episode, alarm, alarm.robot, "",
                                              [r for r in mine if r[1] >= alarm.since_option]))
                    have.add((alarm.robot, alarm.quantity, ""))
                    leg = ""
            for rid in robots:
                if rid == alarm.robot or (rid, alarm.quantity, leg) in have:
                    continue
                rows = self._rose(rid, alarm.quantity, alarm.since_option, leg, bound)
                if rows is None:
                    continue
                out.append(self._alarm_of(episode, alarm, rid, leg, rows))
                alarm.shared_with.append(rid)
                have.add((rid, alarm.quantity, leg))
        return out

    def _raise(self, episode: int, rid: str, quantity: str, s: _Stream, lost: str = "") -> Alarm:
        evidence = {name: [r for _, _, r in rows] for name, rows in s.samples.items()}
        if quantity == "success":
            flagged = sorted(evidence)
        else:
            flagged = sorted(name for name, rows in s.samples.items()
                             if sum(z for _, z, _ in rows) / len(rows) > self.cfg.flag_z)
        alarm = Alarm(episode, self.option, rid, quantity, s.since + 1, evidence, flagged, lost)
        s.restart(self.option)  # the episode's remaining options start afresh
        return alarm

    def rebase(self, table: AbstractionTable,
               allowed: Mapping[str, Mapping[str, float]] | None = None,
               routes: Mapping[str, Iterable[str]] | None = None) -> None:
        """Compare with a new table (and allocation: its masks' caps, its routes) from now on,
        after a re-synthesis; every stream restarts."""
        self.table = table
        self.allowed = dict(allowed or {})
        self.routes = _route_nodes(routes)
        for s in self.streams.values():
            s.restart(self.option)
            s.episode = None
        self.leg_streams, self.history, self.groups, self._loads = {}, {}, {}, {}
        self._set_leg_thresholds()
        self.group_h = self.cfg.group_threshold(self.group_stream_count())
        self.tails = {}
        self.tail_h = self.cfg.tail_threshold(self.tail_stream_count())

    def new_episode(self, allowed: Mapping[str, Mapping[str, float]] | None) -> None:
        """Reset the per-episode totals' caps (an over-route is recorded once per episode)."""
        self.allowed = dict(allowed or {})

    def _row(self, episode, rid, rtype, leg, quantity, measured, mean, ucb, z, stat, h,
             verdict) -> None:
        if self._writer is None:
            return

        def fmt(v: float | None) -> Any:
            return "" if v is None else round(float(v), 8)

        self._writer.writerow({
            "episode": episode, "option": self.option, "robot": rid, "robot_type": rtype,
            "leg": leg, "quantity": quantity, "measured": fmt(measured), "table_mean": fmt(mean),
            "table_ucb": fmt(ucb), "z": fmt(z), "statistic": fmt(stat), "threshold": fmt(h),
            "verdict": verdict,
        })

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _route_nodes(routes: Mapping[str, Iterable[str]] | None) -> dict[str, frozenset[str]] | None:
    """robot -> its points and the depot (``None`` stays ``None``)."""
    if routes is None:
        return None
    return {rid: frozenset(points) | {DEPOT} for rid, points in routes.items()}


def episode_reports(options_csv: Path, before: int | None = None) -> dict[int, dict[str, Any]]:
    """Per episode, what the monitor sees of it, read back from a run's ``options.csv``: the
    robots, their type and their options in order (episodes before ``before`` only).

    The rows hold the numbers the live reports held (written at full precision), so the
    monitor replayed over them reaches the statistics and alarms it reached live. Records of
    an earlier version lack ``start_time_s``; a robot's options then start where its previous
    one ended, which orders the team's options by end time as closely as the durations allow
    (a robot's own options, and so every alarm, keep their order either way).
    """
    episodes: dict[int, dict[str, Any]] = {}
    clock: dict[tuple[int, str], float] = defaultdict(float)
    with options_csv.open(newline="") as f:
        for row in csv.DictReader(f):
            ep, rid = int(row["episode"]), row["robot"]
            if before is not None and ep >= before:
                continue
            rep = episodes.setdefault(ep, {"robots": {}})
            robot = rep["robots"].setdefault(rid, {"type": row["robot_type"], "options": []})
            option = dict(row)
            option["success"] = int(row["success"])
            if not row.get("start_time_s"):
                option["start_time_s"] = clock[(ep, rid)]
            clock[(ep, rid)] = float(option["start_time_s"]) + float(row["duration_s"])
            robot["options"].append(option)
    return episodes


def mission_spreads(calibration: Mapping[str, Any] | None) -> dict[str, float] | None:
    """Robot type -> the spread of a robot's energy over a mission in the team calibration's
    held-out missions (the report's ``mission_factors``: per type, the measured energy over the
    sum of the options' means, its standard deviation): what :class:`Monitor`'s
    ``mission_spreads`` reads. ``None`` where the report has none (a solo calibration)."""
    factors = ((calibration or {}).get("mission_factors") or {}).get("energy") or {}
    out = {t: float(f["bound"]["std"]) for t, f in factors.items()
           if (f.get("bound") or {}).get("std")}
    return out or None


def assumption_check(shares: Mapping[str, Mapping[str, Mapping[str, Any]]] | None,
                     config: MonitorConfig | None = None) -> dict[str, Any]:
    """Whether the team calibration's held-out missions agree with the test's model: every
    robot's and quantity's shared share (the calibration report's ``residual_shares``, made by
    :func:`amarl_sim.abstraction.residuals.shared_share`) at most :attr:`MonitorConfig.shared`. Above it, one mission's draws
    move a robot's residuals more than the test allows for, and strong missions raise false
    alarms. ``holds`` is ``None`` where the report has no shares (a solo calibration, or one
    made before they were recorded)."""
    cfg = config or MonitorConfig()
    measured = [(v["shared"], rid, q, v["n"]) for rid, qs in (shares or {}).items()
                for q, v in qs.items() if v.get("shared") is not None]
    if not measured:
        return {"assumed": cfg.shared, "held_out_largest": None, "holds": None,
                "note": "the calibration report has no held-out residual shares"}
    share, rid, q, n = max(measured)
    holds = share <= cfg.shared
    note = (f"held-out missions: at most {share:.2f} of a residual's variance shared within a "
            f"mission ({rid} {q}, {n} missions), the test assumes {cfg.shared}")
    if not holds:
        note += ": strong missions may raise false alarms (docs/runtime_assurance.md)"
    return {"assumed": cfg.shared, "held_out_largest": round(share, 4), "robot": rid,
            "quantity": q, "missions": n, "holds": holds, "note": note}
