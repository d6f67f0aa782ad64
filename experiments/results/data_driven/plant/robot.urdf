<?xml version='1.0' encoding='utf-8'?>
<robot name="panda">
  <link name="link0">
    <inertial>
      <origin xyz="-0.041018 -0.00014 0.049974" rpy="0 0 0"/>
      <mass value="0.629769"/>
      <inertia ixx="0.00315" ixy="8.2904e-07" ixz="0.00015" iyy="0.00388" iyz="8.2299e-06" izz="0.004285"/>
    </inertial>
  </link>
  <link name="link1">
    <inertial>
      <origin xyz="0.0038758104565381948 0.0020884512067296823 -0.047619246393245954" rpy="0 0 0"/>
      <mass value="4.970691003842885"/>
      <inertia ixx="0.6993831218132528" ixy="0.014096014566874074" ixz="0.0075593544948927924" iyy="0.7105753351193406" iyz="0.020350491608936344" izz="0.05085604551913378"/>
    </inertial>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="link0"/>
    <child link="link1"/>
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
    <dynamics damping="0.1435685830324727" friction="0.30807719989170423"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="-0.009277301956485904 -0.012911613974385967 0.08853121954543704" rpy="0 0 0"/>
      <mass value="0.6441039911227127"/>
      <inertia ixx="0.023268078582909302" ixy="-0.0021541514855606594" ixz="0.012209205121589304" iyy="0.0657989214262911" iyz="0.0002177256755234178" izz="0.07906051542042668"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" effort="87" velocity="2.175"/>
    <dynamics damping="0.1007135620084502" friction="0.36064643520756634"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0.02450938227573893 0.03598209632498035 -0.06967798259623334" rpy="0 0 0"/>
      <mass value="3.1994456230103068"/>
      <inertia ixx="0.051019415713530344" ixy="-0.004619524918950671" ixz="-0.009303709263228991" iyy="0.05015237492394656" iyz="-0.013114735345595518" izz="0.011231099616160391"/>
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
    <dynamics damping="0.10568453351992121" friction="0.24633804420503166"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="-0.04841391297670724 0.11113614774478067 0.031052522119049165" rpy="0 0 0"/>
      <mass value="3.5438339174349687"/>
      <inertia ixx="0.026795680682246373" ixy="0.00841269524475028" ixz="-0.0004639636418632435" iyy="0.01894630512324197" iyz="0.007580707017430229" izz="0.029106199659358227"/>
    </inertial>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" effort="87" velocity="2.175"/>
    <dynamics damping="0.07339776436455246" friction="0.3172585814587538"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="-0.01224645549973802 0.04177054047191569 -0.024045508050637345" rpy="0 0 0"/>
      <mass value="1.2392566138025238"/>
      <inertia ixx="0.03815710037103496" ixy="-0.002179867984730033" ixz="-0.004378322316726827" iyy="0.033354204674507504" iyz="0.0011120178263930613" izz="0.007750040155903699"/>
    </inertial>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
    <dynamics damping="0.05131876169901135" friction="0.15076960550407942"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0.07833170502110348 -0.015169636378827431 -0.011253724691923105" rpy="0 0 0"/>
      <mass value="1.6798785162389553"/>
      <inertia ixx="0.0019377369075797009" ixy="-0.00027586694391605734" ixz="-0.0013518384908809663" iyy="0.0037817453927455665" iyz="0.00039509913992292757" izz="0.0038923600538176353"/>
    </inertial>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" effort="12" velocity="2.61"/>
    <dynamics damping="0.0511162189064713" friction="0.12162581885851122"/>
  </joint>
  <link name="link7">
    <inertial>
      <origin xyz="0.010548894576777552 -0.004565849345060397 0.06145953384957835" rpy="0 0 0"/>
      <mass value="0.7691554759626036"/>
      <inertia ixx="0.013248789809054647" ixy="-0.00043610395399796664" ixz="-0.001359030906920918" iyy="0.010490218507729313" iyz="-0.0010075268769376934" izz="0.004289140364442609"/>
    </inertial>
  </link>
  <joint name="joint7" type="revolute">
    <parent link="link6"/>
    <child link="link7"/>
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
    <dynamics damping="0.02688721538597046" friction="0.10054467546618037"/>
  </joint>
  <!-- flange: massless frame fixed to link7 -->
  <link name="link8">
  </link>
  <joint name="joint8" type="fixed">
    <parent link="link7"/>
    <child link="link8"/>
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
  </joint>
  <link name="payload">
    <inertial>
      <origin xyz="0.1200750754884993 0.005032539958474254 0.04998890650622588" rpy="0 0 0"/>
      <mass value="0.5500446062840949"/>
      <inertia ixx="0.011984477097844136" ixy="-2.952281012257946e-05" ixz="1.622367821058025e-05" iyy="0.014011032747683902" iyz="-7.335219179532783e-06" izz="0.00793312093314332"/>
    </inertial>
  </link>
  <joint name="payload_joint" type="fixed">
    <parent link="link8"/>
    <child link="payload"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
</robot>
