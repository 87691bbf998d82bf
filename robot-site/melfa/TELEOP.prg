' TELEOP.prg -- controller side of Teleop's real-time external control (Mxt).
' Target: MELFA RV-5AS-D on a CR800-D. Written for this project; see
' docs/reference/melfa.md section 3 for the facts it relies on.
'
' Before loading:
'  * Replace 192.168.0.100 in the Open line by the IP of the cell PC that runs
'    teleop-robot-site. The controller answers only that address. If the driver
'    fails its handshake it prints the local IP it used: put exactly that here.
'  * Key switch AUTOMATIC. Mxt does not run in MANUAL (teach) mode; a connected
'    teach pendant must not hold control.
'  * Start this program first, then the PC. After an alarm: reset it (pendant,
'    or the driver's reset over the R3 port 10001), restart this program, then
'    let the PC repeat its NULL handshake.
'
' Parameter MXTTOUT (RT ToolBox3: Online > Parameter), the Mxt link timeout:
'    -1  no timeout. The arm keeps servoing to the last command it received
'        until the next packet, so this program may wait for the PC. If the PC
'        dies, the arm stops at the last commanded pose without an error.
'    >0  raise an error when no packet arrives within that time (unit not
'        confirmed in our sources; ms assumed). Preferred for teleoperation:
'        a dead PC then leaves the controller in a visible error state. With a
'        timeout, start the PC within that time after this program.
'
' Mxt arguments:  Mxt <file no.>, <command type>, <filter time ms>
'    command type: 0 = XYZ, 1 = joint, 2 = motor pulse (not the packet's
'                  SendType numbering). Teleop streams joints: 1.
'    filter time:  low-pass filter on the streamed command, in ms. 10 keeps the
'                  response quick; 100 to 250 softens abrupt stops (fewer
'                  speed-exceed alarms) at the cost of lag. The PC already
'                  limits every per-cycle step to 90 % of the joint speed limit.
'
' Contact (docs/CONTACT.md): this program enables NO compliance control (Cmp
' Pos/Tool/Jnt, CmpG) and NO force sense control (Fsc). Whether either acts on
' the set-points Mxt streams is not confirmed by any source we have, so the
' site does it instead: [contact] mode = "stiffness" (the site's admittance
' stage, with the wrist F/T sensor). If a cell is found where Cmp does act
' during Mxt and it is enabled here, set [contact] mode = "off" on the site:
' the two in series would give the operator neither stiffness.
'
Servo On
' Optional while commissioning: limit the speed override (e.g. Ovrd 10).
' Ovrd 10
Open "ENET:192.168.0.100" As #1
' Hands motion to the UDP stream every control cycle (about 3.5 ms on CR800-D)
' until the PC sends END (Command 255) or an error stops the program.
Mxt 1, 1, 10
Close #1
Hlt
End
