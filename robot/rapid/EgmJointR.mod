MODULE EgmJointR
    ! rtdom's EGM joint-mode routine for the RIGHT arm of the YuMi (IRB 14000):
    ! task T_ROB_R, mechanical unit ROB_R ([egm] right_mech_unit = "rob_r"; RAPID names are
    ! case-insensitive). EgmJointL.mod is the same routine for the left arm.
    !
    ! The controller streams joint feedback to rtdom's servo every SAMPLE_RATE_MS and follows
    ! the joint references rtdom sends back, until the servo falls silent for COMM_TIMEOUT_S,
    ! `rtdom robot stop` stops RAPID, or the controller stops EGM (out-of-bounds reference,
    ! supervision). Then the loop starts a fresh session, so `rtdom servo` can come back
    ! without anyone touching the FlexPendant.
    !
    ! Every number below that rtdom also knows names the rtdom config field it must equal;
    ! tests/robot/test_rapid_modules.py parses this file and fails if one drifts.

    ! The UDPUC transmission protocol device (SIOC_UDPUC.cfg): it names the PC's address and
    ! the servo's port for this arm, [egm] right_port = 6512.
    LOCAL CONST string EGM_DEVICE := "ROB_R";
    LOCAL CONST num EGM_PORT := 6512;  ! [egm] right_port; the device's -RemotePortNumber
    ! The External Motion Interface Data profile (Motion configuration); "default" ships with
    ! the EGM option.
    LOCAL CONST string EGM_PROFILE := "default";

    ! [egm_emulator] comm_timeout_s = 1.0: EGM stops this long after the last reference [s].
    LOCAL CONST num COMM_TIMEOUT_S := 1;
    ! [egm] cycle_s = 0.004: one EgmRobot message per 4 ms [ms].
    LOCAL CONST num SAMPLE_RATE_MS := 4;
    ! [egm_emulator] ref_filter_hz = 20.0: the controller's low-pass on references [Hz].
    LOCAL CONST num LP_FILTER_HZ := 20;
    ! RAPID only: the ramp from the robot's own hold to rtdom's references [s]. rtdom's servo
    ! re-seeds Ruckig at the feedback of each new session, so its first references equal the
    ! arm's position and a short ramp is enough.
    LOCAL CONST num RAMP_IN_S := 0.1;
    ! RAPID only: how long EGMRunJoint runs once the convergence band is met [s]. rtdom
    ! streams continuously, holding still included; a long time keeps one session open until
    ! the PC stops (\CommTimeout) or RAPID is stopped. The loop in main restarts it anyway.
    LOCAL CONST num COND_TIME_S := 1000000;
    ! RAPID only: convergence band per joint [deg] (mciConvergenceMet), the same as
    ! [egm_emulator] convergence_tol_rad = 0.0017 rad = 0.1 deg.
    LOCAL CONST egm_minmax CONVERGENCE_DEG := [-0.1, 0.1];

    ! rtdom's joint limits [deg] in ABB order 1, 2, 3, 4, 5, 6, 7 (joint 7, the arm angle,
    ! travels as the external axis eax_a): rtdom.motion.description.YUMI, from
    ! shared/reference/yumi_kinematics.json. EGM does not take limits; this routine refuses to
    ! start a session with the arm outside them, because rtdom's envelope and IK would clamp
    ! the first reference to the limit, a jump away from where the arm is.
    LOCAL CONST num Q_MIN_DEG{7} := [-168.5, -143.5, -123.5, -290, -88, -229, -168.5];
    LOCAL CONST num Q_MAX_DEG{7} := [168.5, 43.5, 80, 290, 138, 229, 168.5];

    LOCAL VAR egmident egm_id;

    PROC main()
        WHILE TRUE DO
            run_session;
            WaitTime 0.5;  ! no busy loop while the PC is away
        ENDWHILE
    ENDPROC

    LOCAL PROC run_session()
        VAR jointtarget q_now;
        q_now := CJointT();
        IF NOT inside_limits(q_now) THEN
            ErrWrite "rtdom EGM: right arm outside limits", "Joint outside rtdom's joint limits;"
                \RL2:="jog the arm inside them, then run `rtdom robot start` again.";
            Stop;
            RETURN;  ! a restart from here checks again before any EGM
        ENDIF
        EGMReset egm_id;
        EGMGetId egm_id;
        EGMSetupUC ROB_R, egm_id, EGM_PROFILE, EGM_DEVICE \Joint \CommTimeout:=COMM_TIMEOUT_S;
        EGMActJoint egm_id \J1:=CONVERGENCE_DEG \J2:=CONVERGENCE_DEG \J3:=CONVERGENCE_DEG
            \J4:=CONVERGENCE_DEG \J5:=CONVERGENCE_DEG \J6:=CONVERGENCE_DEG \J7:=CONVERGENCE_DEG
            \LpFilter:=LP_FILTER_HZ \SampleRate:=SAMPLE_RATE_MS \StreamStart;
        EGMRunJoint egm_id, EGM_STOP_HOLD \J1 \J2 \J3 \J4 \J5 \J6 \J7 \CondTime:=COND_TIME_S
            \RampInTime:=RAMP_IN_S;
        EGMReset egm_id;
    ERROR
        IF ERRNO = ERR_UDPUC_COMM THEN
            ! The servo fell silent for COMM_TIMEOUT_S: end this session, main starts the next.
            TPWrite "rtdom EGM: right arm, no references for " \Num:=COMM_TIMEOUT_S;
            EGMReset egm_id;
            RETURN;
        ENDIF
    ENDPROC

    LOCAL FUNC bool inside_limits(jointtarget q)
        VAR num q_deg{7};
        q_deg := [q.robax.rax_1, q.robax.rax_2, q.robax.rax_3, q.robax.rax_4, q.robax.rax_5,
                  q.robax.rax_6, q.extax.eax_a];
        FOR i FROM 1 TO 7 DO
            IF q_deg{i} < Q_MIN_DEG{i} OR q_deg{i} > Q_MAX_DEG{i} THEN
                RETURN FALSE;
            ENDIF
        ENDFOR
        RETURN TRUE;
    ENDFUNC
ENDMODULE
