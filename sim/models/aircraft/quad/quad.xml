<?xml version="1.0"?>
<!--
  flightapp quad: a 1.5 kg X-frame quadrotor for the SITL.
  JSBSim does the 6-DoF rigid body, gravity, ground contact, wind and turbulence.
  Rotor forces and moments come in through <external_reactions> whose magnitudes
  sim/dynamics.py sets every step: per-motor thrust ~ k*w^2 after a first-order motor
  lag, the reaction torque of the props about body z, and linear rotor drag on the
  air-relative velocity (three body-axis forces so the drag direction follows the airflow).
  Structural frame: x aft, y right, z up (metres here).
-->
<fdm_config name="quad" version="2.0" release="BETA">
  <fileheader>
    <author>flightapp</author>
    <description>X-frame quadrotor driven by external reactions</description>
  </fileheader>
  <metrics>
    <wingarea unit="M2">0.05</wingarea>
    <wingspan unit="M">0.5</wingspan>
    <chord unit="M">0.1</chord>
    <location name="AERORP" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="EYEPOINT" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="VRP" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </metrics>
  <mass_balance>
    <emptywt unit="KG">1.5</emptywt>
    <location name="CG" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <ixx unit="KG*M2">0.0290</ixx>
    <iyy unit="KG*M2">0.0290</iyy>
    <izz unit="KG*M2">0.0550</izz>
  </mass_balance>
  <ground_reactions>
    <!-- Four skid feet 0.15 m below the CG. -->
    <contact name="foot_fl" type="STRUCTURE">
      <location unit="M"><x>-0.12</x><y>-0.12</y><z>-0.15</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.6</dynamic_friction>
      <spring_coeff unit="N/M">3000</spring_coeff><damping_coeff unit="N/M/SEC">150</damping_coeff>
    </contact>
    <contact name="foot_fr" type="STRUCTURE">
      <location unit="M"><x>-0.12</x><y>0.12</y><z>-0.15</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.6</dynamic_friction>
      <spring_coeff unit="N/M">3000</spring_coeff><damping_coeff unit="N/M/SEC">150</damping_coeff>
    </contact>
    <contact name="foot_rl" type="STRUCTURE">
      <location unit="M"><x>0.12</x><y>-0.12</y><z>-0.15</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.6</dynamic_friction>
      <spring_coeff unit="N/M">3000</spring_coeff><damping_coeff unit="N/M/SEC">150</damping_coeff>
    </contact>
    <contact name="foot_rr" type="STRUCTURE">
      <location unit="M"><x>0.12</x><y>0.12</y><z>-0.15</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.6</dynamic_friction>
      <spring_coeff unit="N/M">3000</spring_coeff><damping_coeff unit="N/M/SEC">150</damping_coeff>
    </contact>
  </ground_reactions>
  <external_reactions>
    <!-- Motors in PX4's quad-X order: 0 front-right, 1 rear-left, 2 front-left, 3 rear-right. -->
    <force name="motor0" frame="BODY">
      <location unit="M"><x>-0.1768</x><y>0.1768</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="motor1" frame="BODY">
      <location unit="M"><x>0.1768</x><y>-0.1768</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="motor2" frame="BODY">
      <location unit="M"><x>-0.1768</x><y>-0.1768</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <force name="motor3" frame="BODY">
      <location unit="M"><x>0.1768</x><y>0.1768</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <moment name="yaw_torque" frame="BODY">
      <direction><x>0</x><y>0</y><z>1</z></direction>
    </moment>
    <force name="drag_x" frame="BODY">
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>1</x><y>0</y><z>0</z></direction>
    </force>
    <force name="drag_y" frame="BODY">
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>0</x><y>1</y><z>0</z></direction>
    </force>
    <force name="drag_z" frame="BODY">
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>1</z></direction>
    </force>
  </external_reactions>
  <propulsion/>
  <aerodynamics/>
</fdm_config>
