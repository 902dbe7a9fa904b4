"""``carslam calibrate``: where the model and recorded drives disagree, and which effect it is.

Pipeline (docs/calibrate.md)::

    drive folders --drive.load_drive--> Drive (odometry, DRIVE_CMD, STATUS, scans; the
                                        gateway's damage counters; never truth.csv)
                  --reference---------> Reference (every scan localised against the walls
                                        with the model's lidar terms, odometry in between;
                                        no world: the SLAM trajectory, source "slam")
                  --fitters.SIGNALS---> SignalResult per signal: residuals of the measured
                                        signal against the model's prediction, normalised by
                                        the model's own noise; gap = max(0, chi2/dof - 1)
                  --fitters.FITTERS---> Candidate per catalogue effect: fitted parameters,
                                        uncertainty, log-likelihood gain, evidence
                  --workflow----------> forward selection (likelihood ratio + BIC) until
                                        nothing significant is left; look-alikes told apart;
                                        what no effect explains reported as unexplained;
                                        OUT/report.json, report.md, plots, model.toml

Plug-in interface (:mod:`carslam.calibrate.fitters`): a module listed in
``fitters.PLUGIN_MODULES`` registers, when imported, its signals
(``register_signal(obj)``: ``obj.name``, ``obj.evaluate(ctx, model) -> SignalResult | None``)
and its fitters (``register_fitter(obj)``: ``obj.name`` = the catalogue effect,
``obj.signals``, ``obj.fit(ctx) -> Candidate | None``).  The non-lidar effects live in
:mod:`carslam.calibrate.signals`, the lidar effects in :mod:`carslam.calibrate.lidar`.
Lidar fitters localise again with candidate parameters through
``ctx.reference_for(i, LidarParams(...))`` (cached), so the lidar terms are fitted jointly
with the reference trajectory.
"""
