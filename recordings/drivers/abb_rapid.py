"""The RAPID module the ABB driver talks to: move to the trajectory's start, run EGM, end it cleanly.

The module is generated for one trajectory (its first waypoint is the ``MoveAbsJ`` target) and one
:class:`~cellscan.recordings.drivers.abb.AbbConfig` (the flag's name, ``\\SampleRate`` and
``\\MaxSpeedDeviation`` come from it, so the driver and the controller cannot disagree). It has not been
run on a controller here: check it against ABB's "Application manual - Externally Guided Motion"
before the first run.
"""

from __future__ import annotations

import numpy as np

from cellscan.recordings.drivers.abb import AbbConfig, order_trajectory, rad_to_deg
from cellscan.recordings.models.trajectory import JointTrajectory

EXTERNAL_AXES_UNUSED = "9E9,9E9,9E9,9E9,9E9,9E9"
"""``extax`` of a ``jointtarget`` on an arm without external axes."""


def rapid_module(trajectory: JointTrajectory, config: AbbConfig, device: str = "UCdevice") -> str:
    """The RAPID module for ``trajectory``.

    Args:
        trajectory: The trajectory the capture will execute (its first waypoint is the start pose).
        config: The driver's settings.
        device: Name of the controller's UDPUC transmission protocol device.

    Returns:
        The module's text (load it into ``config.rapid_task`` and run ``main`` in AUTO).

    Raises:
        DriverError: The trajectory's joints are not the driver's.
    """
    ordered = order_trajectory(trajectory, config.joint_names)
    start_deg = rad_to_deg(ordered.positions[0])
    robax = ",".join(f"{float(v):.4f}" for v in np.asarray(start_deg))
    sample_ms = round(1000.0 / config.rate_hz)
    joints = " ".join(f"\\J{i}:=egm_cond" for i in range(1, 7))
    axes = " ".join(f"\\J{i}" for i in range(1, 7))
    flag = config.run_flag
    return f"""MODULE CellscanEGM
    ! Written by cellscan for a trajectory of {ordered.duration_s:.3f} s. Run main in AUTO: the arm moves
    ! to the start with MoveAbsJ, waits for cellscan to raise {flag}, follows EGM joint targets, and
    ! ends EGM with EGMStop when cellscan lowers {flag}; then it goes back for the next capture.
    PERS bool {flag} := FALSE;
    VAR egmident egm_id;
    VAR intnum egm_stop_int;
    CONST egm_minmax egm_cond := [-0.1, 0.1];
    CONST jointtarget cellscan_start := [[{robax}],[{EXTERNAL_AXES_UNUSED}]];

    PROC main()
        {flag} := FALSE;
        WHILE TRUE DO
            ! Back to the start before every capture (a dry run leaves the arm there).
            MoveAbsJ cellscan_start \\NoEOffs, v100, fine, tool0;
            WaitUntil {flag};
            EGMReset egm_id;
            EGMGetId egm_id;
            EGMSetupUC ROB_1, egm_id, "default", "{device}" \\Joint \\CommTimeout:=5;
            ! SampleRate and MaxSpeedDeviation must match the driver's rate_hz and max_speed_deg_s.
            EGMActJoint egm_id {joints}
                \\LpFilter:=20 \\SampleRate:={sample_ms} \\MaxSpeedDeviation:={config.max_speed_deg_s:g};
            CONNECT egm_stop_int WITH cellscan_stop;
            IPers {flag}, egm_stop_int;
            ! Converges only on EGMStop: the condition time outlasts any capture.
            EGMRunJoint egm_id, EGM_STOP_HOLD {axes} \\CondTime:=1000000 \\RampInTime:=0.05 \\PosCorrGain:=1;
            IDelete egm_stop_int;
            EGMReset egm_id;
        ENDWHILE
    ENDPROC

    TRAP cellscan_stop
        IF NOT {flag} THEN
            EGMStop egm_id, EGM_STOP_HOLD;
        ENDIF
    ENDTRAP
ENDMODULE
"""
